"""A video's cloth track: what the simulate stage hands to the render stage.

The blanket's simulated vertices at every kept frame, the simulation's results, its bed
axes and the body cache (the job inputs of the kept frames), so a render needs no cloth
solver, torch, SMPL or sequence file. One checksummed ``.npz``, written beside and
renamed into place: :func:`read_track` refuses a truncated, altered or other-version
track, naming the file and the field (ARCHITECTURE.md, "File formats").
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import zipfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from farm.contract import BlanketDraw
from farm.errors import DataError
from farm.scene.geometry import BedAxes
from farm.scene.job_inputs import JobInputs

#: Bumped when the layout changes; a reader refuses any other version.
TRACK_VERSION = 2
#: The body cache's array: the job inputs' own ``.npz`` bytes (:meth:`JobInputs.to_bytes`).
_INPUTS_ARRAY = "inputs_npz"
#: The arrays of a track file, with their dtypes (the rest is the JSON header).
_ARRAYS = {
    "frames": np.int32,
    "vertices": np.float32,
    "min_body_distance_m": np.float32,
    "coverage": np.float32,
}


@dataclass
class ClothTrack:
    """One simulation's blanket, frame by frame (see the module docstring)."""

    video: str  # the simulation's video name (its variants add ``_v<k>``)
    spec_digest: str  # of the simulate job's spec
    grid: int
    width_m: float
    length_m: float
    frames: np.ndarray  # (N,) source frame numbers, in order
    vertices: np.ndarray  # (N, (grid + 1)^2, 3) world coordinates, metres
    min_body_distance_m: np.ndarray  # (N,)
    coverage: np.ndarray  # (N,)
    settle_frames: int
    settle_residual_m_s: float | None
    stop_reason: str
    stop_frame: int | None
    message: str
    failure_class: str | None = None
    #: The simulation's own stage seconds (scene, settle, simulate), for the render
    #: stage's result and the benches.
    timings: dict[str, float] = field(default_factory=dict)
    #: The simulation plan's bed axes.
    bed_axes: BedAxes | None = None
    #: A varied blanket's draw (None: a fixed preset), for the renders of its variants.
    blanket_draw: BlanketDraw | None = None
    #: The body cache: the job inputs of the frames the track holds (None: not kept).
    inputs: JobInputs | None = None

    def __post_init__(self) -> None:
        n = len(self.frames)
        v = (self.grid + 1) ** 2
        if self.vertices.shape != (n, v, 3):
            raise ValueError(
                f"a track of {n} frames of a grid of {self.grid} needs vertices of shape"
                f" {(n, v, 3)}, got {self.vertices.shape}"
            )
        for name in ("min_body_distance_m", "coverage"):
            if len(getattr(self, name)) != n:
                raise ValueError(f"{name} has {len(getattr(self, name))} entries for {n} frames")

    def header(self) -> dict[str, object]:
        # A fixed preset's header stays what it was before varied blankets existed.
        drawn = (
            {}
            if self.blanket_draw is None
            else {"blanket_draw": self.blanket_draw.model_dump(mode="json")}
        )
        return {
            "version": TRACK_VERSION,
            "video": self.video,
            "spec_digest": self.spec_digest,
            "grid": self.grid,
            "width_m": self.width_m,
            "length_m": self.length_m,
            "settle_frames": self.settle_frames,
            "settle_residual_m_s": self.settle_residual_m_s,
            "stop_reason": self.stop_reason,
            "stop_frame": self.stop_frame,
            "message": self.message,
            "failure_class": self.failure_class,
            "timings": self.timings,
            "bed_axes": None if self.bed_axes is None else _axes_json(self.bed_axes),
            **drawn,
        }


def _axes_json(axes: BedAxes) -> dict[str, object]:
    """Bed axes as JSON numbers (a float's repr reads back to the same float)."""
    return {
        "origin": [float(x) for x in axes.origin],
        "away": [float(x) for x in axes.away],
        "up": [float(x) for x in axes.up],
        "right": [float(x) for x in axes.right],
        "depth_m": float(axes.depth_m),
    }


def _axes_from_json(raw: dict[str, object]) -> BedAxes:
    def vec(key: str) -> np.ndarray:
        v = np.asarray(raw[key], dtype=np.float64)
        if v.shape != (3,):
            raise ValueError(f"bed_axes.{key} has shape {v.shape}, expected (3,)")
        return v

    return BedAxes(
        origin=vec("origin"),
        away=vec("away"),
        up=vec("up"),
        right=vec("right"),
        depth_m=float(raw["depth_m"]),  # type: ignore[arg-type]
    )


def _digest(header: bytes, arrays: dict[str, np.ndarray]) -> str:
    h = hashlib.sha256(header)
    for name in (*_ARRAYS, _INPUTS_ARRAY):
        if name not in arrays:  # the body cache is optional
            continue
        a = np.ascontiguousarray(arrays[name])
        h.update(name.encode() + str(a.shape).encode() + a.dtype.str.encode())
        h.update(a.tobytes())
    return h.hexdigest()


def write_track(path: Path, track: ClothTrack) -> str:
    """Write ``track`` to ``path`` (beside, then renamed into place); returns its SHA-256."""
    arrays = {name: np.asarray(getattr(track, name), dtype=dt) for name, dt in _ARRAYS.items()}
    if track.inputs is not None:
        arrays[_INPUTS_ARRAY] = np.frombuffer(track.inputs.to_bytes(), dtype=np.uint8)
    header = json.dumps(track.header(), sort_keys=True).encode()
    digest = _digest(header, arrays)
    buf = io.BytesIO()
    np.savez(buf, header=np.frombuffer(header, dtype=np.uint8), sha256=np.array(digest), **arrays)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    with tmp.open("wb") as fh:
        fh.write(buf.getbuffer())
        fh.flush()
        os.fsync(fh.fileno())
    tmp.replace(path)
    return digest


def read_track(path: Path) -> tuple[ClothTrack, str]:
    """The track in ``path`` and its SHA-256, checked; :class:`DataError` naming the file
    and the field when it is missing, truncated, altered or of another version."""
    try:
        with np.load(path, allow_pickle=False) as z:
            raw = {k: z[k] for k in z.files}
    except FileNotFoundError:
        raise DataError(
            path, None, "the cloth track the simulate stage writes", "no such file"
        ) from None
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as exc:
        raise DataError(path, None, "a cloth track (.npz)", f"unreadable: {exc}") from None
    missing = [k for k in ("header", "sha256", *_ARRAYS) if k not in raw]
    if missing:
        raise DataError(path, missing[0], "a cloth track's arrays", "missing")
    header_bytes = raw["header"].tobytes()
    try:
        header = json.loads(header_bytes)
    except ValueError as exc:
        raise DataError(path, "header", "a JSON header", str(exc)) from None
    if header.get("version") != TRACK_VERSION:
        raise DataError(
            path,
            "version",
            f"cloth track version {TRACK_VERSION} (simulate the video again)",
            repr(header.get("version")),
        )
    digest = _digest(header_bytes, {k: raw[k] for k in (*_ARRAYS, _INPUTS_ARRAY) if k in raw})
    if str(raw["sha256"]) != digest:
        raise DataError(path, "sha256", "the checksum of its contents", "does not match")
    try:
        track = ClothTrack(
            video=header["video"],
            spec_digest=header["spec_digest"],
            grid=int(header["grid"]),
            width_m=float(header["width_m"]),
            length_m=float(header["length_m"]),
            frames=raw["frames"],
            vertices=raw["vertices"],
            min_body_distance_m=raw["min_body_distance_m"],
            coverage=raw["coverage"],
            settle_frames=int(header["settle_frames"]),
            settle_residual_m_s=header["settle_residual_m_s"],
            stop_reason=header["stop_reason"],
            stop_frame=header["stop_frame"],
            message=header["message"],
            failure_class=header.get("failure_class"),
            timings=dict(header.get("timings") or {}),
            bed_axes=_axes_from_json(header["bed_axes"]) if header.get("bed_axes") else None,
            blanket_draw=(
                BlanketDraw.model_validate(header["blanket_draw"])
                if header.get("blanket_draw")
                else None
            ),
        )
    except (KeyError, TypeError, ValueError) as exc:
        raise DataError(path, "header", "a complete cloth track header", str(exc)) from None
    if _INPUTS_ARRAY in raw:
        try:
            track.inputs = JobInputs.from_bytes(raw[_INPUTS_ARRAY].tobytes())
        except (KeyError, ValueError, OSError, zipfile.BadZipFile) as exc:
            raise DataError(path, _INPUTS_ARRAY, "the job inputs of its frames", str(exc)) from None
        held = [int(f) for f in track.frames]
        if [int(f) for f in track.inputs.frames] != held:
            raise DataError(
                path, _INPUTS_ARRAY, f"the job inputs of frames {held}", str(track.inputs.frames)
            )
    return track, digest
