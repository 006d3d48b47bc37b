"""SMPL model files: find the right one for a gender, read it, check its arrays.

The official ``.pkl`` files hold chumpy objects and a scipy sparse ``J_regressor``;
they are read with :mod:`farm.dataset.safe_pickle` (chumpy is never imported).
``.npz`` conversions with the same keys work too. The arrays are validated before
smplx sees them, so a wrong or damaged file fails with the file and key named
instead of a shape error deep inside a batch of poses.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from scipy import sparse

from farm.dataset.safe_pickle import load_restricted_pickle
from farm.dataset.smpl_layout import N_JOINTS
from farm.errors import DataError

GENDERS: tuple[str, ...] = ("neutral", "male", "female")
N_VERTICES = 6890
N_POSE_BASIS = 207
MIN_BETAS = 10

#: 3DPW's gender codes (and spelled-out names) to SMPL model genders.
_GENDER_CODES = {
    "m": "male",
    "male": "male",
    "f": "female",
    "female": "female",
    "n": "neutral",
    "neutral": "neutral",
}

#: The arrays an SMPL model file must hold, in the order they are written: also the
#: array fields of :class:`SmplModelData` (smplx's ``data_struct``) besides ``J``.
REQUIRED_KEYS: tuple[str, ...] = (
    "v_template",
    "f",
    "shapedirs",
    "posedirs",
    "J_regressor",
    "weights",
    "kintree_table",
)


def model_file_names(gender: str) -> tuple[str, ...]:
    """File names a model of ``gender`` may have, in order of preference."""
    code = {"male": "m", "female": "f", "neutral": "neutral"}[gender]
    names = [f"SMPL_{gender.upper()}.pkl", f"SMPL_{gender.upper()}.npz"]
    for version in ("1.0.0", "1.1.0"):
        for stem in (
            f"basicModel_{code}_lbs_10_207_0_v{version}",
            f"basicmodel_{code}_lbs_10_207_0_v{version}",
        ):
            names += [f"{stem}.pkl", f"{stem}.npz"]
    return tuple(dict.fromkeys(names))


def normalize_gender(value: Any, *, source: str | Path = "<gender>", key: str = "gender") -> str:
    """'m' / 'f' (3DPW) or 'male' / 'female' / 'neutral' to a model gender."""
    if isinstance(value, bytes):
        value = value.decode("latin1")
    text = str(value).strip().lower()
    if text not in _GENDER_CODES:
        raise DataError(
            source, key, "a gender 'm', 'f', 'male', 'female' or 'neutral'", repr(value)
        )
    return _GENDER_CODES[text]


def find_smpl_model(smpl_dir: Path, gender: str, *, neutral_fallback: bool = False) -> Path:
    """The model file for ``gender`` in ``smpl_dir`` or its ``smpl/`` subfolder.

    Names are matched case-insensitively (``SMPL_MALE.pkl``, the official
    ``basicmodel_m_lbs_10_207_0_v1.0.0.pkl`` and their ``.npz`` conversions). The
    neutral model stands in for a missing gendered one only when asked to, since
    it puts a differently shaped body where 3DPW's fit says the person is.
    """
    gender = normalize_gender(gender)
    folders = [smpl_dir, smpl_dir / "smpl"]
    if not any(d.is_dir() for d in folders):
        raise DataError(smpl_dir, None, "a folder holding SMPL model files", "no such folder")
    listing: dict[str, Path] = {}
    for d in folders:
        if d.is_dir():
            for p in sorted(d.iterdir()):
                listing.setdefault(p.name.lower(), p)
    wanted = model_file_names(gender)
    for name in wanted:
        if name.lower() in listing:
            return listing[name.lower()]
    if neutral_fallback and gender != "neutral":
        return find_smpl_model(smpl_dir, "neutral")
    raise DataError(
        smpl_dir,
        None,
        f"a {gender} SMPL model named one of {', '.join(wanted[:3])}, ... (also under smpl/)",
        "none found"
        + ("" if gender == "neutral" else "; the neutral model is used only on request"),
    )


@dataclass(frozen=True)
class SmplModelData:
    """A validated SMPL model, as plain arrays (smplx's ``data_struct``)."""

    path: Path
    v_template: np.ndarray  # (6890, 3) float64
    f: np.ndarray  # (T, 3) int64
    shapedirs: np.ndarray  # (6890, 3, >= 10) float64
    posedirs: np.ndarray  # (6890, 3, 207) float64
    J_regressor: np.ndarray  # (24, 6890) float64, dense
    weights: np.ndarray  # (6890, 24) float64
    kintree_table: np.ndarray  # (2, 24) int64, root parent -1
    J: np.ndarray  # (24, 3): J_regressor @ v_template

    @property
    def parents(self) -> np.ndarray:
        return self.kintree_table[0]

    @property
    def num_betas(self) -> int:
        return int(self.shapedirs.shape[-1])

    def rest_joints(self, betas: np.ndarray) -> np.ndarray:
        """(24, 3) joints of the shaped body in rest pose (``J(betas)``)."""
        b = np.asarray(betas, dtype=np.float64)
        v = self.v_template + self.shapedirs[:, :, : len(b)] @ b
        return self.J_regressor @ v


def _as_array(path: Path, key: str, value: Any, dtype: type | np.dtype) -> np.ndarray:
    if sparse.issparse(value):
        value = value.toarray()
    try:
        arr = np.asarray(value, dtype=dtype)
    except (TypeError, ValueError) as exc:
        raise DataError(path, key, "a numeric array", type(value).__name__) from exc
    if arr.dtype.kind == "f" and not np.all(np.isfinite(arr)):
        raise DataError(path, key, "finite values", "NaN or infinite entries")
    return arr


def _check_shape(path: Path, key: str, arr: np.ndarray, shape: tuple[int | None, ...]) -> None:
    ok = arr.ndim == len(shape) and all(
        s is None or s == a for s, a in zip(shape, arr.shape, strict=True)
    )
    if not ok:
        want = "x".join("N" if s is None else str(s) for s in shape)
        raise DataError(path, key, f"shape {want}", "x".join(map(str, arr.shape)) or "a scalar")


def _read_raw(path: Path) -> dict[str, Any]:
    suffix = path.suffix.lower()
    if suffix == ".npz":
        try:
            with np.load(path, allow_pickle=False) as z:
                raw: Any = {k: z[k] for k in z.files}
        except FileNotFoundError as exc:
            raise DataError(path, None, "an existing file", "no such file") from exc
        except (ValueError, OSError, EOFError) as exc:
            raise DataError(path, None, "a readable .npz archive of arrays", str(exc)) from exc
        # J_regressor may be stored as its sparse parts.
        if "J_regressor" not in raw and {"J_regressor.data", "J_regressor.indices"} <= set(raw):
            raw["J_regressor"] = sparse.csc_matrix(
                (raw["J_regressor.data"], raw["J_regressor.indices"], raw["J_regressor.indptr"]),
                shape=tuple(raw["J_regressor.shape"]),
            )
    elif suffix == ".pkl":
        raw = load_restricted_pickle(path, allow_smpl_objects=True)
    else:
        raise DataError(path, None, "a .pkl or .npz SMPL model file", f"suffix {path.suffix!r}")
    if not isinstance(raw, dict):
        raise DataError(path, None, "a dict of model arrays at the top level", type(raw).__name__)
    return raw


def load_smpl_model(path: Path) -> SmplModelData:
    """Read and validate one SMPL model file (.pkl official layout, or .npz)."""
    path = Path(path)
    raw = _read_raw(path)
    for key in REQUIRED_KEYS:
        if key not in raw:
            raise DataError(path, key, "this key (an SMPL model file)", "missing")
    v_template = _as_array(path, "v_template", raw["v_template"], np.float64)
    _check_shape(path, "v_template", v_template, (N_VERTICES, 3))
    faces = _as_array(path, "f", raw["f"], np.int64)
    _check_shape(path, "f", faces, (None, 3))
    if faces.size and (faces.min() < 0 or faces.max() >= N_VERTICES):
        raise DataError(
            path, "f", f"vertex indices in 0..{N_VERTICES - 1}", f"{faces.min()}..{faces.max()}"
        )
    shapedirs = _as_array(path, "shapedirs", raw["shapedirs"], np.float64)
    _check_shape(path, "shapedirs", shapedirs, (N_VERTICES, 3, None))
    if shapedirs.shape[2] < MIN_BETAS:
        raise DataError(
            path, "shapedirs", f"at least {MIN_BETAS} shape components", str(shapedirs.shape[2])
        )
    posedirs = _as_array(path, "posedirs", raw["posedirs"], np.float64)
    _check_shape(path, "posedirs", posedirs, (N_VERTICES, 3, N_POSE_BASIS))
    j_regressor = _as_array(path, "J_regressor", raw["J_regressor"], np.float64)
    _check_shape(path, "J_regressor", j_regressor, (N_JOINTS, N_VERTICES))
    weights = _as_array(path, "weights", raw["weights"], np.float64)
    _check_shape(path, "weights", weights, (N_VERTICES, N_JOINTS))
    kintree = _as_array(path, "kintree_table", raw["kintree_table"], np.int64)
    _check_shape(path, "kintree_table", kintree, (2, N_JOINTS))
    kintree = kintree.copy()
    kintree[0, 0] = -1  # stored as uint32 4294967295 in the official files
    parents = kintree[0, 1:]
    if np.any(parents < 0) or np.any(parents >= np.arange(1, N_JOINTS)):
        raise DataError(
            path, "kintree_table", "each joint's parent listed before it", str(kintree[0].tolist())
        )
    joints = j_regressor @ v_template
    return SmplModelData(
        path=path,
        v_template=v_template,
        f=faces,
        shapedirs=shapedirs,
        posedirs=posedirs,
        J_regressor=j_regressor,
        weights=weights,
        kintree_table=kintree,
        J=joints,
    )
