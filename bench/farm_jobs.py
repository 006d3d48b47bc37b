"""Helpers the benches use to drive ``farm job`` and compare frames.

Not a bench itself: ``bench/bench_render_quality.py`` and ``bench/bench_stages.py``
import it as a sibling (``python bench/NAME.py`` puts ``bench/`` on ``sys.path``).

- ``farm sample`` and ``farm job`` as subprocesses: :func:`farm_cmd`, :func:`run_logged`
  (output in a log, wall-clock seconds, exit on failure), :func:`ensure_sample`,
  :func:`job_args` (one job of the sample's :data:`SEQUENCE`, subject 0, from frame 0),
  :func:`add_profile_options` / :func:`profile_job_args` (those with the bench's
  --profile, --scale and settle frames), :func:`cloth_toml` / :func:`toml_table` (a
  ``--config`` file);
- what a job leaves under its ``--out`` folder: :func:`video_path`,
  :func:`promoted_result` (the promoted video's ``meta.json``), :func:`work_result`
  (``.work/<job>/result.json``), :func:`video_result` (the first, else the second);
- frames: :func:`ssim` (Wang et al. 2004: Gaussian window, sigma 1.5, over the
  channels; scikit-image's when installed, else the same formula with OpenCV, see
  :data:`SSIM_IMPL`), :func:`psnr`, :func:`blanket_box`, :func:`reference_profile` (the
  converged render they are scored against);
- :func:`work_folder` (a temporary work folder, or ``--out`` kept), :func:`finite` and
  :func:`write_figures` (the ``--json`` file).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import cv2
import numpy as np
from rich.console import Console

from farm.contract import RENDER_PROFILES, JobResult, RenderProfile
from farm.storage.layout import read_manifest

#: The sample's sequence and split the benches' job runs on (``farm sample`` writes it).
SEQUENCE = "courtyard_pair_00"
#: 3DPW's frames (portrait), for the benches' --full-size.
FULL_W, FULL_H = 1080, 1920
SPLIT = "test"
#: The video of that job (subject 0, from frame 0).
VIDEO = f"{SEQUENCE}_s0_f00000"


# -- SSIM and PSNR -------------------------------------------------------------------------


def _ssim_cv2(a: np.ndarray, b: np.ndarray) -> float:
    """Wang et al.'s SSIM with an 11 x 11 Gaussian window (sigma 1.5), K1 0.01, K2 0.03,
    data range 255, averaged over the channels and over the map less its 5-pixel border
    (as scikit-image's ``gaussian_weights=True, use_sample_covariance=False``)."""
    c1, c2 = (0.01 * 255) ** 2, (0.03 * 255) ** 2
    a = a.astype(np.float64)
    b = b.astype(np.float64)
    if a.ndim == 2:
        a, b = a[..., None], b[..., None]

    def blur(x: np.ndarray) -> np.ndarray:
        return cv2.GaussianBlur(x, (11, 11), 1.5, borderType=cv2.BORDER_REFLECT)

    scores = []
    for ch in range(a.shape[2]):
        x, y = a[..., ch], b[..., ch]
        mx, my = blur(x), blur(y)
        vx = blur(x * x) - mx * mx
        vy = blur(y * y) - my * my
        cxy = blur(x * y) - mx * my
        s = ((2 * mx * my + c1) * (2 * cxy + c2)) / ((mx * mx + my * my + c1) * (vx + vy + c2))
        scores.append(float(s[5:-5, 5:-5].mean()))
    return float(np.mean(scores))


try:
    from skimage.metrics import structural_similarity as _sk_ssim

    SSIM_IMPL = "scikit-image"

    def ssim(a: np.ndarray, b: np.ndarray) -> float:
        return float(
            _sk_ssim(
                a,
                b,
                channel_axis=2 if a.ndim == 3 else None,
                data_range=255,
                gaussian_weights=True,
                sigma=1.5,
                use_sample_covariance=False,
            )
        )

except ImportError:  # pragma: no cover - depends on the environment
    SSIM_IMPL = "OpenCV (bench's own)"
    ssim = _ssim_cv2


def psnr(a: np.ndarray, b: np.ndarray) -> float:
    mse = float(np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2))
    return math.inf if mse == 0 else 10 * math.log10(255.0**2 / mse)


def blanket_box(mask: np.ndarray, margin: int) -> tuple[int, int, int, int] | None:
    """(y0, y1, x0, x1) of the mask's pixels over 50 %, grown by ``margin`` and kept at
    least 11 pixels a side (the SSIM window); None for an empty mask."""
    ys, xs = np.nonzero(mask > 127)
    if len(ys) == 0:
        return None
    h, w = mask.shape
    y0, y1 = max(0, ys.min() - margin), min(h, ys.max() + 1 + margin)
    x0, x1 = max(0, xs.min() - margin), min(w, xs.max() + 1 + margin)
    while y1 - y0 < 11 and (y0 > 0 or y1 < h):
        y0, y1 = max(0, y0 - 1), min(h, y1 + 1)
    while x1 - x0 < 11 and (x0 > 0 or x1 < w):
        x0, x1 = max(0, x0 - 1), min(w, x1 + 1)
    return int(y0), int(y1), int(x0), int(x1)


def reference_profile(samples: int, adaptive: float) -> RenderProfile:
    """The converged reference the benches score a profile against: the ``paper``
    profile's settings with ``samples`` samples per pixel, no time limit, no denoising,
    the adaptive threshold ``adaptive`` (0: every pixel gets every sample)."""
    return RenderProfile.named("paper").model_copy(
        update={
            "name": "reference",
            "max_samples": samples,
            "time_limit_s": 0.0,
            "adaptive_threshold": adaptive,
            "denoise": False,
            # Exact, and cheaper: nothing of the blanket lies outside its projected box
            # (the body and bed are holdouts, there is no shadow catcher), so the border
            # render keeps every pixel the score looks at.
            "crop_to_blanket": True,
        }
    )


# -- farm sample, farm job -----------------------------------------------------------------


def add_job_bench_options(ap: argparse.ArgumentParser) -> None:
    """The options every bench of farm jobs takes: the render device, an existing
    sample, a work folder to keep, a JSON file for the figures."""
    ap.add_argument("--device", default="cpu", choices=("cpu", "cuda", "optix"))
    ap.add_argument("--sample", type=Path, help="an existing sample root (default: write one)")
    ap.add_argument("--out", type=Path, help="work in this folder and keep it")
    ap.add_argument("--json", type=Path, help="write the figures to this file")


def farm_cmd() -> list[str]:
    """The ``farm`` command of this interpreter's environment."""
    script = Path(sys.executable).with_name("farm")
    if script.is_file():
        return [str(script)]
    return [sys.executable, "-c", "from farm.cli import app; app()"]


def _env() -> dict[str, str]:
    env = dict(os.environ)
    env.setdefault("COLUMNS", "160")  # Rich's result table in the logs, unfolded
    return env


def run_logged(cmd: list[str], log: Path, what: str) -> float:
    """Run ``cmd`` with its output in ``log``; its wall-clock seconds. Exits on failure."""
    log.parent.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    with log.open("w") as fh:
        rc = subprocess.run(cmd, stdout=fh, stderr=subprocess.STDOUT, env=_env()).returncode
    wall = time.perf_counter() - t0
    if rc != 0:
        tail = "\n".join(log.read_text(errors="replace").splitlines()[-30:])
        raise SystemExit(f"{what} failed (exit {rc}); log {log}:\n{tail}")
    return wall


def ensure_sample(
    farm: list[str],
    root: Path,
    frames: int,
    log: Path,
    size: tuple[int, int] | None = None,
    scenes: str | None = None,
) -> float:
    """Write the generated sample (``farm sample``, ``frames`` frames, ``size`` = (width,
    height) or its default, ``scenes`` a scene set or the default one) at ``root``
    unless one is there; the seconds it took (0 if there)."""
    if (root / "3DPW" / "sequenceFiles").is_dir():
        return 0.0
    cmd = [*farm, "sample", str(root), "--frames", str(frames)]
    if size is not None:
        cmd += ["--width", str(size[0]), "--height", str(size[1])]
    if scenes is not None:
        cmd += ["--scenes", scenes]
    return run_logged(cmd, log, "farm sample")


def job_args(root: Path, frames: int, grid: int, seed: int, device: str) -> list[str]:
    """``farm job``'s arguments for the sample at ``root``: :data:`SEQUENCE`, subject 0,
    from frame 0, ``frames`` frames (the video :data:`VIDEO`)."""
    args = [str(root / "3DPW"), "--smpl", str(root / "smpl"), "--sequence", SEQUENCE]
    args += ["--subject", "0", "--start", "0", "--frames", str(frames)]
    args += ["--grid", str(grid), "--seed", str(seed), "--device", device]
    return args


def add_profile_options(ap: argparse.ArgumentParser) -> None:
    """The options of the jobs' render profile: --profile (a named one) and --scale."""
    ap.add_argument("--profile", default="fast", choices=tuple(RENDER_PROFILES))
    ap.add_argument("--scale", type=float, help="render resolution scale (default: the profile's)")


def profile_job_args(
    args: argparse.Namespace, root: Path, work: Path, settle_max: int | None
) -> list[str]:
    """:func:`job_args` from the bench's options, with its --profile, --scale and a
    ``work/cloth.toml`` --config of its settle frames (``args.settle`` to ``settle_max``)."""
    cfg = work / "cloth.toml"
    cfg.write_text(cloth_toml(args.settle, settle_max))
    common = job_args(root, args.frames, args.grid, args.seed, args.device)
    common += ["--profile", args.profile, "--config", str(cfg)]
    if args.scale is not None:
        common += ["--scale", str(args.scale)]
    return common


def toml_table(name: str, values: dict[str, object]) -> str:
    """A TOML table of scalars, ``[name]`` first."""
    lines = [f"[{name}]"]
    for k, v in values.items():
        if isinstance(v, bool):
            lines.append(f"{k} = {'true' if v else 'false'}")
        elif isinstance(v, int | float):
            lines.append(f"{k} = {v!r}")
        elif isinstance(v, str):
            lines.append(f"{k} = {json.dumps(v)}")
        else:
            raise TypeError(f"{k}: {v!r} is not a scalar")
    return "\n".join(lines) + "\n"


def cloth_toml(settle: int | None, settle_max: int | None) -> str:
    """The ``[cloth]`` table of the settle frames given (``""`` if neither)."""
    cloth: dict[str, object] = {}
    if settle is not None:
        cloth["settle_frames"] = settle
    if settle_max is not None:
        cloth["settle_max_frames"] = settle_max
    return toml_table("cloth", cloth) if cloth else ""


# -- what a job leaves under its --out folder ----------------------------------------------


def video_path(out: Path, video: str) -> Path:
    """Where ``video`` is promoted under ``out``."""
    return out / SPLIT / SEQUENCE / video


def promoted_result(out: Path, video: str) -> tuple[JobResult, Path]:
    """The promoted video's result (its ``meta.json``, which has the compositing time
    ``result.json`` lacks) and folder."""
    video_dir = video_path(out, video)
    return read_manifest(video_dir).result, video_dir


def work_result(out: Path, name: str | None = None) -> JobResult:
    """The ``result.json`` of the job's work folder under ``out/.work``: the one named
    ``name`` (less its last suffix), or the only one; exactly one, else ValueError."""
    (work,) = [
        p for p in (out / ".work").iterdir() if name is None or p.name.rsplit(".", 1)[0] == name
    ]
    return JobResult.model_validate_json((work / "result.json").read_text())


def video_result(out: Path, video: str) -> tuple[JobResult, Path]:
    """:func:`promoted_result`; the work folder's ``result.json`` if nothing was
    promoted."""
    video_dir = video_path(out, video)
    if (video_dir / "meta.json").is_file():
        return promoted_result(out, video)
    return work_result(out, video), video_dir


# -- the bench's own folder and figures ----------------------------------------------------


@contextmanager
def work_folder(out: Path | None, prefix: str, console: Console) -> Iterator[Path]:
    """``out`` (made, and kept after), or a new temporary folder (removed after)."""
    work = out or Path(tempfile.mkdtemp(prefix=prefix))
    work.mkdir(parents=True, exist_ok=True)
    try:
        yield work
    finally:
        if out:
            console.print(f"work folder kept: {work}")
        else:
            shutil.rmtree(work, ignore_errors=True)


def finite(x: object) -> object:
    """``x`` with NaN and infinities as None (JSON has neither)."""
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if isinstance(x, dict):
        return {k: finite(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [finite(v) for v in x]
    return x


def write_figures(path: Path, figures: dict, console: Console) -> None:
    """``figures`` as JSON at ``path`` (:func:`finite`: NaN and infinities as null)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(finite(figures), indent=1))
    console.print(f"figures written to {path}")
