#!/usr/bin/env bash
# One prepared GPU check, for a machine with an NVIDIA GPU (run from the repository's
# root: `bash bench/gpu_check.sh [FRAMES]`). It installs what it needs (scripts/setup.sh:
# the venv, bpy, the project), writes a sample at 3DPW's real size (1080 x 1920),
# simulates one video once on the CPU (`farm job --stage simulate`), renders that same
# cloth track with the `fast`, `balanced` and `paper` profiles on the CPU, with CUDA and with OptiX
# (`--stage render --device ...`), and prints one table: render seconds per frame
# (Blender's own render_s over the frames: GPU-seconds on a GPU) and the SSIM of each
# GPU render against the CPU render of the same profile, inside the blanket's box;
# then 1, 2 and 3 render processes sharing the GPU (GPU_CHECK_SHARE), wall seconds per
# frame of all of them together: whether `farm worker --concurrency` > 1 pays on a GPU.
# A device that is not there is reported as such (the job fails its probe), not hidden.
set -uo pipefail
cd "$(dirname "$0")/.."

FRAMES=${1:-4}
WORK=${GPU_CHECK_DIR:-$(mktemp -d /tmp/gpu_check.XXXXXX)}
SEQ=courtyard_pair_00

if [ ! -x .venv/bin/farm ]; then
    bash scripts/setup.sh || { echo "gpu_check: setup failed" >&2; exit 1; }
fi
FARM=.venv/bin/farm
nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv,noheader || true

"$FARM" sample "$WORK/sample" --frames $((FRAMES + 30)) --width 1080 --height 1920 >/dev/null \
    || { echo "gpu_check: farm sample failed" >&2; exit 1; }
common=(job "$WORK/sample/3DPW" --smpl "$WORK/sample/smpl" --sequence "$SEQ" --subject 0
        --frames "$FRAMES" --track "$WORK/track.npz")
echo "gpu_check: simulating once on the CPU ($FRAMES frames at 1080 x 1920)"
"$FARM" "${common[@]}" --out "$WORK/sim" --stage simulate --profile fast >"$WORK/sim.log" 2>&1 \
    || { tail -20 "$WORK/sim.log"; exit 1; }

for profile in fast balanced paper; do
    for device in cpu cuda optix; do
        out="$WORK/$profile-$device"
        echo "gpu_check: rendering $profile on $device"
        "$FARM" "${common[@]}" --out "$out" --stage render --profile "$profile" \
            --device "$device" >"$out.log" 2>&1 || echo "  ($device failed: see $out.log)"
    done
done

# Several render processes sharing the one GPU (`farm worker --concurrency K` on a GPU
# node): K render jobs of the same track at once (variants 0..K-1, `fast`, OptiX), the
# wall seconds of all of them, so throughput can be compared with one process at a time.
SHARE=${GPU_CHECK_SHARE:-"1 2 3"}
for k in $SHARE; do
    echo "gpu_check: $k render process(es) sharing the GPU"
    t0=$(date +%s.%N)
    for v in $(seq 0 $((k - 1))); do
        "$FARM" "${common[@]}" --out "$WORK/share$k" --stage render --variant "$v" \
            --profile fast --device optix >"$WORK/share$k-$v.log" 2>&1 &
    done
    wait
    t1=$(date +%s.%N)
    echo "$k $t0 $t1" >>"$WORK/share.txt"
done

.venv/bin/python - "$WORK" "$SEQ" <<'EOF'
"""The tables: render seconds per frame per profile and device, SSIM against the CPU;
then the throughput of K render processes sharing the GPU."""
import json
import sys
from pathlib import Path

import cv2
import numpy as np
from skimage.metrics import structural_similarity

work, seq = Path(sys.argv[1]), sys.argv[2]


def video(out: Path) -> Path | None:
    found = sorted(out.glob(f"test/{seq}/*/meta.json"))
    return found[0].parent if found else None


def render_s_per_frame(out: Path) -> float | None:
    results = sorted(out.glob(".work/*/result.json"))
    if not results:
        return None
    r = json.loads(results[0].read_text())
    n = len(r["frames_written"])
    return r["timings"]["render_s"] / n if n and r["stop_reason"] != "error" else None


def box_ssim(a: Path, b: Path) -> float:
    vals = []
    for img in sorted(a.glob("image_*.jpg")):
        mask = cv2.imread(str(a / "masks" / (img.stem + ".png")), cv2.IMREAD_GRAYSCALE)
        ys, xs = np.nonzero(mask > 127)
        if not len(xs):
            continue
        m = 16
        y0, y1 = max(ys.min() - m, 0), ys.max() + m
        x0, x1 = max(xs.min() - m, 0), xs.max() + m
        ca = cv2.imread(str(img))[y0:y1, x0:x1]
        cb = cv2.imread(str(b / img.name))[y0:y1, x0:x1]
        vals.append(structural_similarity(ca, cb, channel_axis=2, data_range=255))
    return float(np.mean(vals)) if vals else float("nan")


print(f"{'profile':8} {'device':6} {'render s/frame':>15} {'SSIM vs CPU':>12}")
for profile in ("fast", "balanced", "paper"):
    cpu = video(work / f"{profile}-cpu")
    for device in ("cpu", "cuda", "optix"):
        out = work / f"{profile}-{device}"
        spf, v = render_s_per_frame(out), video(out)
        ssim = "-" if v is None or cpu is None else f"{box_ssim(cpu, v):.4f}"
        shown = "failed" if spf is None else f"{spf:.3f}"
        print(f"{profile:8} {device:6} {shown:>15} {ssim:>12}")
share = work / "share.txt"
if share.is_file():
    print(f"\n{'processes':>9} {'wall s':>8} {'frames':>7} {'wall s / frame':>15} {'vs 1':>6}")
    base = None
    for line in share.read_text().split("\n"):
        if not line.strip():
            continue
        k, t0, t1 = line.split()
        frames = 0
        for r in (work / f"share{k}").glob(".work/*/result.json"):
            res = json.loads(r.read_text())
            if res["stop_reason"] != "error":
                frames += len(res["frames_written"])
        wall = float(t1) - float(t0)
        per = wall / frames if frames else float("nan")
        base = per if base is None else base
        print(f"{k:>9} {wall:8.1f} {frames:7d} {per:15.3f} {base / per:5.2f}x")
print(f"(work folder: {work})")
EOF
