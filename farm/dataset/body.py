"""Per-frame SMPL bodies through smplx, the way the paper computes them.

The paper loads the ground-truth bodies with the SMPL-X package; so does this module:
``smplx.SMPL`` built from a validated :class:`~farm.dataset.smpl_model.SmplModelData`
(passed as ``data_struct``, so .npz models and the chumpy-free reader work), run in
batches on the CPU without gradients. Results are float32 numpy arrays.
"""

from __future__ import annotations

import contextlib
import io
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import torch

from farm.dataset.smpl_layout import N_JOINTS
from farm.dataset.smpl_model import (
    REQUIRED_KEYS,
    SmplModelData,
    find_smpl_model,
    load_smpl_model,
    model_file_names,
    normalize_gender,
)
from farm.errors import DataError

DEFAULT_BATCH = 128
N_BETAS = 10


@dataclass(frozen=True)
class BodyFrames:
    """Bodies for N frames (float32, or float64 from a float64 model)."""

    vertices: np.ndarray  # (N, 6890, 3)
    joints: np.ndarray  # (N, 24, 3): SMPL's joints
    keypoints: np.ndarray  # (N, 45, 3): smplx's output (24 joints + face/feet/tips)


class BodyModel:
    """One SMPL model ready to pose: ``forward(poses, betas, trans)``.

    Computes in float32 (smplx's default) unless built with ``dtype=torch.float64``,
    which the job inputs use so that shifting the body to the origin loses nothing, and
    the export so that its ground truth does not depend on torch's thread count.
    """

    def __init__(self, model: SmplModelData, gender: str = "neutral", *, dtype=torch.float32):
        import smplx  # heavy: only where bodies are computed

        self.model = model
        self.gender = normalize_gender(gender)
        self._dtype = dtype
        self._np_dtype = np.float64 if dtype == torch.float64 else np.float32
        struct = SimpleNamespace(**{key: getattr(model, key) for key in REQUIRED_KEYS})
        # smplx prints a notice about 10-component models; keep the output clean.
        with contextlib.redirect_stdout(io.StringIO()):
            self._smpl = smplx.SMPL(
                model_path=str(model.path),
                data_struct=struct,
                num_betas=N_BETAS,
                gender=self.gender,
                dtype=dtype,
            ).eval()

    @classmethod
    def from_dir(
        cls, smpl_dir: Path, gender: str, *, neutral_fallback: bool = False, dtype=torch.float32
    ) -> BodyModel:
        """The model for ``gender`` ('m'/'f' as 3DPW writes it, or a full name)."""
        gender = normalize_gender(gender)
        path = find_smpl_model(smpl_dir, gender, neutral_fallback=neutral_fallback)
        neutral_names = {n.lower() for n in model_file_names("neutral")}
        used = "neutral" if path.name.lower() in neutral_names else gender
        st = path.stat()
        return cls(_cached_model(path, st.st_mtime_ns, st.st_size), used, dtype=dtype)

    @property
    def faces(self) -> np.ndarray:
        return self.model.f.astype(np.int32)

    def rest_joints(self, betas: np.ndarray) -> np.ndarray:
        """(24, 3) rest-pose joints of the shaped body; joint 0 is the rotation centre."""
        return self.model.rest_joints(np.asarray(betas, dtype=np.float64)[:N_BETAS])

    def forward(
        self,
        poses: np.ndarray,
        betas: np.ndarray,
        trans: np.ndarray | None = None,
    ) -> BodyFrames:
        """Bodies for axis-angle ``poses`` (N, 72), ``betas`` (10,) or (N, 10), ``trans``.

        With ``trans`` the result is in world coordinates (smplx adds it after
        skinning); without, the body is posed about its rest-pose root.
        """
        poses = np.asarray(poses, dtype=np.float64)
        n = len(poses)
        if poses.ndim != 2 or poses.shape[1] != 3 * N_JOINTS:
            raise DataError("<poses>", "poses", f"shape Nx{3 * N_JOINTS}", str(poses.shape))
        betas = np.asarray(betas, dtype=np.float64)
        if betas.ndim == 1:
            betas = np.broadcast_to(betas[:N_BETAS], (n, min(len(betas), N_BETAS)))
        betas = betas[:, :N_BETAS]
        if betas.shape[1] < N_BETAS:
            betas = np.pad(betas, ((0, 0), (0, N_BETAS - betas.shape[1])))
        if trans is not None:
            trans = np.asarray(trans, dtype=np.float64)
            if trans.shape != (n, 3):
                raise DataError("<trans>", "trans", f"shape {n}x3", str(trans.shape))
        verts, joints, keyp = [], [], []
        with torch.inference_mode():
            for s in range(0, n, DEFAULT_BATCH):
                e = min(n, s + DEFAULT_BATCH)

                def t(a: np.ndarray) -> torch.Tensor:
                    return torch.tensor(np.asarray(a), dtype=self._dtype)

                out = self._smpl(
                    betas=t(betas[s:e]),
                    global_orient=t(poses[s:e, :3]),
                    body_pose=t(poses[s:e, 3:]),
                    transl=t(trans[s:e]) if trans is not None else t(np.zeros((e - s, 3))),
                )
                verts.append(out.vertices.numpy().astype(self._np_dtype))
                keyp.append(out.joints.numpy().astype(self._np_dtype))
                joints.append(keyp[-1][:, :N_JOINTS])
        if n == 0:
            v = self.model.v_template.shape[0]
            return BodyFrames(
                np.zeros((0, v, 3), self._np_dtype),
                np.zeros((0, N_JOINTS, 3), self._np_dtype),
                np.zeros((0, 45, 3), self._np_dtype),
            )
        return BodyFrames(np.concatenate(verts), np.concatenate(joints), np.concatenate(keyp))


@lru_cache(maxsize=6)
def _cached_model(path: Path, mtime_ns: int, size: int) -> SmplModelData:
    """Parsed models, keyed by file identity (a rewritten file is read again)."""
    return load_smpl_model(path)


def load_body_model(smpl_dir: Path, gender: str, *, neutral_fallback: bool = False) -> BodyModel:
    """Shorthand for :meth:`BodyModel.from_dir`."""
    return BodyModel.from_dir(smpl_dir, gender, neutral_fallback=neutral_fallback)
