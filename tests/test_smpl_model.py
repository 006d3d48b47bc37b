"""The generated SMPL model, the chumpy-free reader, and bodies through smplx."""

from __future__ import annotations

import contextlib
import io
import pickle
import shutil
import sys
import types
from pathlib import Path

import numpy as np
import pytest
import torch
from scipy import sparse

from farm.dataset.body import BodyModel
from farm.dataset.smpl_layout import PARENTS
from farm.dataset.smpl_model import (
    REQUIRED_KEYS,
    SmplModelData,
    find_smpl_model,
    load_smpl_model,
    normalize_gender,
)
from farm.errors import DataError
from farm.sample.body_mesh import KEYPOINT_VERTEX_IDS, check_closed_genus0


def save_smpl_npz(model: SmplModelData, path: Path) -> None:
    """Write a model as the common chumpy-free ``.npz`` conversion (same keys)."""
    np.savez(path, **{key: getattr(model, key) for key in (*REQUIRED_KEYS, "J")})


@pytest.fixture(scope="module")
def models(smpl_dir: Path) -> dict[str, Path]:
    return {g: smpl_dir / f"SMPL_{g.upper()}.pkl" for g in ("neutral", "male", "female")}


def _raw(path: Path) -> dict:
    with path.open("rb") as fh:
        return pickle.load(fh, encoding="latin1")


# --- the generated model ---------------------------------------------------------------


def test_generated_files_have_the_official_layout(models: dict[str, Path], smpl_dir: Path) -> None:
    raw = _raw(models["neutral"])
    assert raw["v_template"].shape == (6890, 3)
    assert raw["f"].shape == (13776, 3)
    assert raw["shapedirs"].shape == (6890, 3, 10)
    assert raw["posedirs"].shape == (6890, 3, 207)
    assert isinstance(raw["J_regressor"], sparse.csc_matrix)
    assert raw["J_regressor"].shape == (24, 6890)
    assert raw["weights"].shape == (6890, 24)
    assert raw["kintree_table"].shape == (2, 24)
    assert int(raw["kintree_table"][0, 0]) == 4294967295
    assert raw["kintree_table"][0, 1:].tolist() == list(PARENTS[1:])
    assert raw["bs_style"] == "lbs" and raw["bs_type"] == "lrotmin"
    np.testing.assert_allclose(raw["J_regressor"] @ raw["v_template"], raw["J"], atol=1e-12)
    h36m = np.load(smpl_dir / "J_regressor_h36m.npy")
    assert h36m.shape == (17, 6890)
    np.testing.assert_allclose(h36m.sum(axis=1), 1.0, atol=1e-9)
    assert (h36m >= 0).all()


def test_surface_is_one_closed_genus0_mesh(models: dict[str, Path]) -> None:
    raw = _raw(models["male"])
    check_closed_genus0(raw["f"].astype(np.int64), 6890)
    # Outward orientation: positive enclosed volume, plausible for a person (40-110 l).
    v, f = raw["v_template"], raw["f"].astype(np.int64)
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    volume = np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6
    assert 0.04 < volume < 0.11


def test_weights_and_regressor_are_convex(models: dict[str, Path]) -> None:
    raw = _raw(models["female"])
    w = raw["weights"]
    assert (w >= 0).all()
    np.testing.assert_allclose(w.sum(axis=1), 1.0, atol=1e-9)
    assert ((w > 0).sum(axis=1) <= 4).all()
    # Joints blend smoothly: a good share of vertices is influenced by two or more joints.
    assert ((w > 0.05).sum(axis=1) >= 2).mean() > 0.2
    reg = raw["J_regressor"].toarray()
    assert (reg >= 0).all()
    np.testing.assert_allclose(reg.sum(axis=1), 1.0, atol=1e-9)
    assert ((reg > 0).sum(axis=1) >= 4).all()


def _inside(points: np.ndarray, v: np.ndarray, f: np.ndarray) -> np.ndarray:
    """Generalised winding number > 0.5: the point is inside the closed mesh."""
    out = []
    for p in points:
        a, b, c = (v[f[:, i]] - p for i in range(3))
        la, lb, lc = (np.linalg.norm(x, axis=1) for x in (a, b, c))
        num = np.einsum("ij,ij->i", a, np.cross(b, c))
        den = (
            la * lb * lc
            + np.einsum("ij,ij->i", a, b) * lc
            + np.einsum("ij,ij->i", b, c) * la
            + np.einsum("ij,ij->i", c, a) * lb
        )
        out.append(np.sum(2 * np.arctan2(num, den)) / (4 * np.pi))
    return np.array(out) > 0.5


@pytest.mark.parametrize("gender", ["neutral", "male", "female"])
def test_body_is_human_shaped(models: dict[str, Path], gender: str) -> None:
    m = load_smpl_model(models[gender])
    v, j = m.v_template, m.J
    height = v[:, 1].max() - v[:, 1].min()
    assert 1.55 < height < 1.9
    # y up: head above the pelvis above the knees above the ankles; left is +x.
    assert j[15, 1] > j[12, 1] > j[9, 1] > j[0, 1] > j[4, 1] > j[7, 1]
    assert j[1, 0] > 0 > j[2, 0] and j[16, 0] > 0 > j[17, 0]
    # T-pose: wrists out at shoulder height, about 1.3-1.6 m apart.
    assert abs(j[20, 1] - j[16, 1]) < 0.05
    assert 1.2 < j[20, 0] - j[21, 0] < 1.7
    # Every joint lies inside the body.
    assert _inside(j, v, m.f).all()
    # smplx's extra keypoints sit where they belong: nose in front (+z), toes ahead of heels.
    nose = v[KEYPOINT_VERTEX_IDS["nose"]]
    assert nose[2] > j[15, 2] + 0.05 and nose[1] > j[12, 1]
    assert v[KEYPOINT_VERTEX_IDS["LBigToe"], 2] > v[KEYPOINT_VERTEX_IDS["LHeel"], 2] + 0.15
    assert v[KEYPOINT_VERTEX_IDS["lmiddle"], 0] > j[22, 0]


def test_genders_differ_in_proportions(models: dict[str, Path]) -> None:
    male, female = load_smpl_model(models["male"]), load_smpl_model(models["female"])
    np.testing.assert_array_equal(male.f, female.f)

    def height(m):
        return np.ptp(m.v_template[:, 1])

    assert height(male) > height(female) + 0.08
    shoulders = lambda m: m.J[16, 0] - m.J[17, 0]  # noqa: E731
    hips = lambda m: m.J[1, 0] - m.J[2, 0]  # noqa: E731
    assert shoulders(male) / hips(male) > shoulders(female) / hips(female) + 0.2


def test_betas_change_the_shape_smoothly(models: dict[str, Path]) -> None:
    m = load_smpl_model(models["neutral"])
    heights = []
    for b0 in (-2.0, -1.0, 0.0, 1.0, 2.0):
        betas = np.zeros(10)
        betas[0] = b0
        v = m.v_template + m.shapedirs @ betas
        heights.append(np.ptp(v[:, 1]))
    steps = np.diff(heights)
    assert (steps > 0.03).all() and np.ptp(steps) < 0.01
    # Girth (beta 1) widens the waist, leaves the height nearly alone.
    betas = np.zeros(10)
    betas[1] = 2.0
    v = m.v_template + m.shapedirs @ betas
    waist = np.abs(m.v_template[:, 1] - m.J[3, 1]) < 0.03
    assert np.ptp(v[waist, 0]) > 1.1 * np.ptp(m.v_template[waist, 0])
    assert abs(np.ptp(v[:, 1]) - np.ptp(m.v_template[:, 1])) < 0.02
    # Joints stay inside the shaped body.
    for k in range(10):
        betas = np.zeros(10)
        betas[k] = 2.5
        shaped = m.v_template + m.shapedirs @ betas
        assert _inside(m.J_regressor @ shaped, shaped, m.f).all(), f"beta {k}"


def test_posedirs_bulge_a_bent_knee(models: dict[str, Path]) -> None:
    m = load_smpl_model(models["neutral"])
    assert np.abs(m.posedirs).max() > 1e-4
    assert np.abs(m.posedirs).max() < 0.05
    bm = BodyModel(m)
    pose = np.zeros((1, 72))
    pose[0, 3 * 4] = 1.4  # left knee bent
    with torch.inference_mode():
        full = bm.forward(pose, np.zeros(10)).vertices[0]
    unbent = bm.forward(np.zeros((1, 72)), np.zeros(10)).vertices[0]
    moved = np.linalg.norm(full - unbent, axis=1)
    assert moved.max() > 0.2  # the shin swung
    assert np.isfinite(full).all()


# --- loading without chumpy ------------------------------------------------------------


def test_generated_pickle_loads_without_chumpy(models: dict[str, Path], monkeypatch) -> None:
    monkeypatch.setitem(sys.modules, "chumpy", None)  # any import of chumpy now fails
    m = load_smpl_model(models["male"])
    raw = _raw(models["male"])
    np.testing.assert_array_equal(m.v_template, raw["v_template"])
    np.testing.assert_array_equal(m.J_regressor, raw["J_regressor"].toarray())
    assert m.kintree_table[0, 0] == -1
    assert m.f.dtype == np.int64 and m.f.shape == (13776, 3)


def _chumpy_like_pickle(path: Path, arrays: dict, protocol: int, *, with_x: bool = True) -> None:
    """Write a pickle whose objects are of class ``chumpy.ch.Ch``, like the official files.

    A throwaway class stands for chumpy's: ``__getstate__`` gives its ``__dict__`` with
    the array under ``x`` (plus bookkeeping), as chumpy's ``Ch`` does. The module
    exists only while pickling.
    """

    class Ch:
        def __init__(self, x):
            if with_x:
                self.x = x
            else:
                self.a = x
            self._dirty_vars = set()
            self._itr = None

        def __getstate__(self):
            return dict(self.__dict__)

    Ch.__module__ = "chumpy.ch"
    Ch.__qualname__ = "Ch"
    fake_chumpy = types.ModuleType("chumpy")
    fake_ch = types.ModuleType("chumpy.ch")
    fake_ch.Ch = Ch
    fake_chumpy.ch = fake_ch
    payload = {}
    for key, value in arrays.items():
        if key in ("v_template", "shapedirs", "weights", "J", "posedirs"):
            payload[key] = Ch(value)
        else:
            payload[key] = value
    saved = {k: sys.modules.get(k) for k in ("chumpy", "chumpy.ch")}
    sys.modules["chumpy"], sys.modules["chumpy.ch"] = fake_chumpy, fake_ch
    try:
        with path.open("wb") as fh:
            pickle.dump(payload, fh, protocol=protocol)
    finally:
        for k, v in saved.items():
            if v is None:
                sys.modules.pop(k, None)
            else:
                sys.modules[k] = v


@pytest.mark.parametrize("protocol", [1, 2])
def test_chumpy_objects_load_without_chumpy(
    models: dict[str, Path], tmp_path: Path, protocol: int, monkeypatch
) -> None:
    raw = _raw(models["female"])
    path = tmp_path / "basicModel_f_lbs_10_207_0_v1.0.0.pkl"
    _chumpy_like_pickle(path, raw, protocol)
    assert b"chumpy.ch" in path.read_bytes()
    monkeypatch.setitem(sys.modules, "chumpy", None)
    monkeypatch.setitem(sys.modules, "chumpy.ch", None)
    m = load_smpl_model(path)
    np.testing.assert_array_equal(m.v_template, raw["v_template"])
    np.testing.assert_array_equal(m.shapedirs, raw["shapedirs"])
    np.testing.assert_array_equal(m.weights, raw["weights"])
    np.testing.assert_array_equal(m.J_regressor, raw["J_regressor"].toarray())
    assert sys.modules["chumpy"] is None  # never replaced by a real import
    assert find_smpl_model(tmp_path, "f") == path


def test_chumpy_object_without_array_is_a_data_error(
    models: dict[str, Path], tmp_path: Path
) -> None:
    path = tmp_path / "SMPL_MALE.pkl"
    _chumpy_like_pickle(path, _raw(models["male"]), 2, with_x=False)
    with pytest.raises(DataError) as err:
        load_smpl_model(path)
    assert str(path) in str(err.value) and "chumpy.ch.Ch" in str(err.value)


def test_pickle_with_code_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "SMPL_NEUTRAL.pkl"
    path.write_bytes(pickle.dumps({"v_template": shutil.rmtree}, protocol=2))
    with pytest.raises(DataError) as err:
        load_smpl_model(path)
    assert "shutil" in str(err.value) and str(path) in str(err.value)


# --- .npz models, file names, genders --------------------------------------------------


def test_npz_model_matches_pickle(models: dict[str, Path], tmp_path: Path) -> None:
    m = load_smpl_model(models["male"])
    npz_dir = tmp_path / "models"
    (npz_dir / "smpl").mkdir(parents=True)
    save_smpl_npz(m, npz_dir / "smpl" / "SMPL_MALE.npz")
    found = find_smpl_model(npz_dir, "m")
    assert found.name == "SMPL_MALE.npz"
    m2 = load_smpl_model(found)
    np.testing.assert_array_equal(m.posedirs, m2.posedirs)
    rng = np.random.default_rng(3)
    poses = rng.normal(0, 0.3, (5, 72))
    betas = rng.normal(0, 1, 10)
    a = BodyModel.from_dir(npz_dir, "m").forward(poses, betas)
    b = BodyModel(m, "male").forward(poses, betas)
    np.testing.assert_allclose(a.vertices, b.vertices, atol=1e-6)


def test_file_names_and_gender_selection(models: dict[str, Path], tmp_path: Path) -> None:
    root = tmp_path / "official"
    (root / "smpl").mkdir(parents=True)
    shutil.copy(models["male"], root / "smpl" / "basicmodel_m_lbs_10_207_0_v1.0.0.pkl")
    shutil.copy(models["female"], root / "basicModel_f_lbs_10_207_0_v1.0.0.pkl")
    assert find_smpl_model(root, "m").name == "basicmodel_m_lbs_10_207_0_v1.0.0.pkl"
    assert find_smpl_model(root, "female").name == "basicModel_f_lbs_10_207_0_v1.0.0.pkl"
    with pytest.raises(DataError) as err:
        find_smpl_model(root, "neutral")
    assert "SMPL_NEUTRAL.pkl" in str(err.value)
    shutil.copy(models["neutral"], root / "basicModel_neutral_lbs_10_207_0_v1.0.0.pkl")
    assert find_smpl_model(root, "n").name.startswith("basicModel_neutral")
    # A missing gendered model is not silently replaced by the neutral one.
    (root / "basicModel_f_lbs_10_207_0_v1.0.0.pkl").unlink()
    with pytest.raises(DataError, match="female"):
        find_smpl_model(root, "f")
    assert find_smpl_model(root, "f", neutral_fallback=True).name.startswith("basicModel_neutral")
    bm = BodyModel.from_dir(root, "f", neutral_fallback=True)
    assert bm.gender == "neutral"
    assert normalize_gender("m") == "male" and normalize_gender(b"f") == "female"
    with pytest.raises(DataError, match="gender"):
        normalize_gender("x")


# --- malformed model files -------------------------------------------------------------


@pytest.mark.parametrize(
    ("key", "damage", "expected"),
    [
        ("v_template", lambda a: a[:-1], "6890x3"),
        ("shapedirs", lambda a: a[:, :, :5], "at least 10"),
        ("posedirs", lambda a: a[:, :, :200], "6890x3x207"),
        ("J_regressor", lambda a: a[:23], "24x6890"),
        ("weights", lambda a: a[:, :23], "6890x24"),
        ("kintree_table", lambda a: a[:, :20], "2x24"),
        ("f", lambda a: a[:, :2], "Nx3"),
        ("shapedirs", lambda a: np.where(np.arange(10) == 3, np.nan, a), "finite"),
        ("v_template", lambda a: a * np.inf, "finite"),
        ("weights", None, "missing"),
    ],
)
def test_malformed_model_names_file_and_key(
    models: dict[str, Path], tmp_path: Path, key: str, damage, expected: str
) -> None:
    raw = _raw(models["neutral"])
    if damage is None:
        del raw[key]
    else:
        raw[key] = damage(raw[key])
    path = tmp_path / "SMPL_NEUTRAL.pkl"
    with path.open("wb") as fh:
        pickle.dump(raw, fh, protocol=2)
    with pytest.raises(DataError) as err:
        load_smpl_model(path)
    msg = str(err.value)
    assert str(path) in msg and repr(key) in msg and expected in msg


def test_truncated_model_file(models: dict[str, Path], tmp_path: Path) -> None:
    path = tmp_path / "SMPL_MALE.pkl"
    path.write_bytes(models["male"].read_bytes()[:5000])
    with pytest.raises(DataError) as err:
        load_smpl_model(path)
    assert str(path) in str(err.value) and "pickle" in str(err.value)


# --- bodies through smplx --------------------------------------------------------------


def test_smplx_opens_generated_pickle_directly(
    models: dict[str, Path], monkeypatch: pytest.MonkeyPatch
) -> None:
    import smplx

    rng = np.random.default_rng(0)
    poses = rng.normal(0, 0.3, (7, 72))
    betas = rng.normal(0, 1, 10)
    trans = rng.normal(0, 1, (7, 3))
    with contextlib.redirect_stdout(io.StringIO()):
        direct = smplx.SMPL(model_path=str(models["female"]), gender="female", num_betas=10)
    with torch.inference_mode():
        ref = direct(
            betas=torch.tensor(np.tile(betas, (7, 1)), dtype=torch.float32),
            global_orient=torch.tensor(poses[:, :3], dtype=torch.float32),
            body_pose=torch.tensor(poses[:, 3:], dtype=torch.float32),
            transl=torch.tensor(trans, dtype=torch.float32),
        )
    monkeypatch.setattr("farm.dataset.body.DEFAULT_BATCH", 3)  # 7 poses: three batches
    ours = BodyModel(load_smpl_model(models["female"]), "female").forward(poses, betas, trans)
    assert ours.vertices.dtype == np.float32 and ours.vertices.shape == (7, 6890, 3)
    assert ours.joints.shape == (7, 24, 3) and ours.keypoints.shape == (7, 45, 3)
    np.testing.assert_allclose(ours.vertices, ref.vertices.numpy(), atol=1e-5)
    np.testing.assert_allclose(ours.keypoints, ref.joints.numpy(), atol=1e-5)


def test_root_joint_is_rest_root_plus_trans(models: dict[str, Path]) -> None:
    bm = BodyModel(load_smpl_model(models["male"]), "male")
    rng = np.random.default_rng(1)
    poses = rng.normal(0, 0.5, (4, 72))
    betas = rng.normal(0, 1, 10)
    trans = rng.normal(0, 2, (4, 3))
    out = bm.forward(poses, betas, trans)
    np.testing.assert_allclose(out.joints[:, 0], bm.rest_joints(betas)[0] + trans, atol=1e-5)
