"""Body models behind one interface: SMPL-A from synthetic SMPL-format files, and anny.

The SMPL-A tests write small random SMPL-format models (24 joints in SMPL's tree, a few vertices
per joint) in every file form the loader accepts, and check the forward against a plain numpy
implementation written here from the SMPL paper. One conformance class runs on both backends.
"""

from __future__ import annotations

import pickle
import sys
import types

import numpy as np
import pytest
import scipy.sparse
import torch
from scipy.spatial.transform import Rotation

from anonymizer.body.interface import KEYPOINT_NAMES, BodyModel, BodyOutput
from anonymizer.body.registry import BODY_MODELS, load_body_model
from anonymizer.body.smpl import KEYPOINT_JOINTS, SMPL_KEYPOINT_VERTEX_IDS, SMPLABody, read_smpl_model
from anonymizer.core.errors import ConfigError, ModelFileError

F64 = torch.float64
SMPL_PARENTS = (-1, 0, 0, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 9, 9, 12, 13, 14, 16, 17, 18, 19, 20, 21)
# Rough joint layout of a 1.7 m adult in SMPL's frame (metres, y up, facing +z, left is +x).
JOINT_LAYOUT = np.array([
    [0.0, 0.90, 0.0], [0.08, 0.82, 0.0], [-0.08, 0.82, 0.0], [0.0, 1.00, -0.02],
    [0.09, 0.48, 0.01], [-0.09, 0.48, 0.01], [0.0, 1.12, -0.02], [0.09, 0.08, -0.03],
    [-0.09, 0.08, -0.03], [0.0, 1.20, -0.01], [0.10, 0.02, 0.10], [-0.10, 0.02, 0.10],
    [0.0, 1.45, -0.01], [0.07, 1.38, -0.01], [-0.07, 1.38, -0.01], [0.0, 1.55, 0.02],
    [0.18, 1.40, -0.02], [-0.18, 1.40, -0.02], [0.45, 1.40, -0.03], [-0.45, 1.40, -0.03],
    [0.70, 1.40, -0.02], [-0.70, 1.40, -0.02], [0.78, 1.40, -0.02], [-0.78, 1.40, -0.02],
])  # fmt: skip
PER_JOINT = 4  # vertices 4j .. 4j+3 sit around joint j
N_VERTS = 24 * PER_JOINT
HEAD, NECK, L_ANKLE, R_ANKLE, L_FOOT, R_FOOT, L_KNEE = 15, 12, 7, 8, 10, 11, 4
VERTEX_IDS = {
    "nose": PER_JOINT * HEAD, "left_eye": PER_JOINT * HEAD + 1, "right_eye": PER_JOINT * HEAD + 2,
    "left_ear": PER_JOINT * HEAD + 3, "right_ear": PER_JOINT * NECK,
    "left_big_toe": PER_JOINT * L_FOOT, "left_small_toe": PER_JOINT * L_FOOT + 1, "left_heel": PER_JOINT * L_ANKLE,
    "right_big_toe": PER_JOINT * R_FOOT, "right_small_toe": PER_JOINT * R_FOOT + 1, "right_heel": PER_JOINT * R_ANKLE,
}  # fmt: skip
# Written here from COCO's definition, independently of the library's table.
COCO_FROM_SMPL_JOINT = {
    "left_shoulder": 16, "right_shoulder": 17, "left_elbow": 18, "right_elbow": 19, "left_wrist": 20,
    "right_wrist": 21, "left_hip": 1, "right_hip": 2, "left_knee": 4, "right_knee": 5,
    "left_ankle": 7, "right_ankle": 8,
}  # fmt: skip


def synthetic_smpl(seed: int = 0) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """Random SMPL-format arrays (official key names and layouts) and a kid template."""
    rng = np.random.default_rng(seed)
    v_template = np.repeat(JOINT_LAYOUT, PER_JOINT, axis=0) + rng.normal(0.0, 0.03, (N_VERTS, 3))
    v_template[PER_JOINT * HEAD] = JOINT_LAYOUT[HEAD] + [0.0, 0.0, 0.10]  # the nose is in front of the head
    v_template[PER_JOINT * HEAD + 3, 1] = JOINT_LAYOUT[HEAD, 1] + 0.12  # crown: top of the mesh
    weights = np.zeros((N_VERTS, 24))
    for v in range(N_VERTS):
        j = v // PER_JOINT
        weights[v, j] += 0.6
        weights[v, max(SMPL_PARENTS[j], 0)] += 0.3
        weights[v, rng.integers(0, 24)] += 0.1
    j_regressor = np.zeros((24, N_VERTS))
    for j in range(24):
        j_regressor[j, PER_JOINT * j : PER_JOINT * (j + 1)] = rng.dirichlet(np.ones(PER_JOINT))
    kintree = np.array([[4294967295] + list(SMPL_PARENTS[1:]), list(range(24))], dtype=np.int64)
    arrays = {
        "v_template": v_template,
        "shapedirs": rng.normal(0.0, 0.01, (N_VERTS, 3, 10)),
        "posedirs": rng.normal(0.0, 0.002, (N_VERTS, 3, 207)),
        "J_regressor": j_regressor,
        "weights": weights,
        "kintree_table": kintree,
        "f": rng.integers(0, N_VERTS, (40, 3)).astype(np.uint32),
        "bs_style": "lbs",  # extra keys of the official files are ignored
    }
    # A smaller body somewhere else: the loader must centre it before taking the difference.
    kid = 0.6 * v_template + rng.normal(0.0, 0.005, v_template.shape) + np.array([0.3, -0.2, 0.5])
    return arrays, kid


def reference_forward(arrays, kid, shape, global_orient, body_pose, transl):
    """SMPL-A for one frame in float64 numpy, straight from the SMPL paper, with loops."""
    t = arrays["v_template"]
    kid_direction = (kid - kid.mean(0)) - t
    directions = np.concatenate([arrays["shapedirs"], kid_direction[..., None]], axis=2)
    v_shaped = t + directions @ shape
    j_rest = arrays["J_regressor"] @ v_shaped
    rot = [Rotation.from_rotvec(r).as_matrix() for r in np.vstack([global_orient, body_pose])]
    feature = np.concatenate([(r - np.eye(3)).ravel() for r in rot[1:]])
    v_posed = v_shaped + arrays["posedirs"] @ feature
    world = []
    for j, p in enumerate(SMPL_PARENTS):
        local = np.eye(4)
        local[:3, :3] = rot[j]
        local[:3, 3] = j_rest[j] - (j_rest[p] if p >= 0 else 0.0)
        world.append(local if p < 0 else world[p] @ local)
    skin = []
    for j in range(24):
        undo_rest = np.eye(4)
        undo_rest[:3, 3] = -j_rest[j]
        skin.append(world[j] @ undo_rest)
    verts = np.zeros_like(v_posed)
    for v in range(len(v_posed)):
        blended = sum(arrays["weights"][v, j] * skin[j] for j in range(24))
        verts[v] = (blended @ np.append(v_posed[v], 1.0))[:3]
    joints = np.array([w[:3, 3] for w in world]) + transl
    verts = verts + transl
    keypoints = np.array([
        joints[COCO_FROM_SMPL_JOINT[n]] if n in COCO_FROM_SMPL_JOINT else verts[VERTEX_IDS[n]] for n in KEYPOINT_NAMES
    ])  # fmt: skip
    return verts, joints, keypoints


# --- writing the file forms -------------------------------------------------------------------


class _FakeCh:
    """Pickles like chumpy's leaf ``Ch``: its ``__dict__``, the value under ``x``."""

    def __init__(self, x):
        self.x = np.asarray(x, dtype=np.float64)
        self._dirty_vars = set()
        self._itr = None
        self._depends_on_deps = {}

    def __getstate__(self):
        return dict(self.__dict__)


class _FakeChumpyExpression(_FakeCh):
    """A derived chumpy node (``chumpy.ch_ops.add``), which holds no stored array."""


def _fake_chumpy_modules(monkeypatch):
    ch = types.ModuleType("chumpy.ch")
    ops = types.ModuleType("chumpy.ch_ops")
    _FakeCh.__module__, _FakeCh.__qualname__ = "chumpy.ch", "Ch"
    _FakeChumpyExpression.__module__, _FakeChumpyExpression.__qualname__ = "chumpy.ch_ops", "add"
    ch.Ch, ops.add = _FakeCh, _FakeChumpyExpression
    monkeypatch.setitem(sys.modules, "chumpy", types.ModuleType("chumpy"))
    monkeypatch.setitem(sys.modules, "chumpy.ch", ch)
    monkeypatch.setitem(sys.modules, "chumpy.ch_ops", ops)


class _Py2StylePickler(pickle.Pickler):
    """Writes ndarrays as Python 2 did: raw data as a str, read back through latin1."""

    def reducer_override(self, obj):
        if type(obj) is np.ndarray:
            reconstruct, args, state = obj.__reduce__()
            version, shape, dtype, fortran, raw = state
            return reconstruct, args, (version, shape, dtype, fortran, raw.decode("latin1"))
        return NotImplemented


def write_model(folder, form: str, arrays=None, name=None):
    """Write ``arrays`` (default: the synthetic model) as one of the accepted file forms."""
    arrays = dict(arrays if arrays is not None else synthetic_smpl()[0])
    path = folder / (name or f"model_{form}.{'npz' if form == 'npz' else 'pkl'}")
    if form == "npz":
        np.savez(path, **{k: v for k, v in arrays.items() if isinstance(v, np.ndarray)})
    elif form == "plain":
        path.write_bytes(pickle.dumps(arrays, protocol=4))
    elif form == "sparse":
        arrays["J_regressor"] = scipy.sparse.csc_matrix(arrays["J_regressor"])
        path.write_bytes(pickle.dumps(arrays, protocol=4))
    elif form in ("chumpy0", "chumpy2", "official"):
        with pytest.MonkeyPatch.context() as mp:
            _fake_chumpy_modules(mp)
            arrays["shapedirs"] = _FakeCh(arrays["shapedirs"])
            arrays["v_template"] = _FakeCh(arrays["v_template"])
            arrays["J_regressor"] = scipy.sparse.csc_matrix(arrays["J_regressor"])
            if form == "official":
                # The official files: protocol 2 from Python 2, scipy's old module path.
                with path.open("wb") as handle:
                    _Py2StylePickler(handle, protocol=2).dump(arrays)
                data = path.read_bytes()
                assert b"cscipy.sparse._csc\ncsc_matrix\n" in data
                path.write_bytes(data.replace(b"cscipy.sparse._csc\ncsc_matrix\n", b"cscipy.sparse.csc\ncsc_matrix\n"))
            else:
                path.write_bytes(pickle.dumps(arrays, protocol=0 if form == "chumpy0" else 2))
    else:
        raise AssertionError(form)
    return path


@pytest.fixture(scope="module")
def smpl_files(tmp_path_factory):
    folder = tmp_path_factory.mktemp("smpl")
    arrays, kid = synthetic_smpl()
    np.save(folder / "kid_template.npy", kid)
    return {"folder": folder, "arrays": arrays, "kid": kid, "kid_path": folder / "kid_template.npy", "npz": write_model(folder, "npz")}


def make_body(smpl_files, dtype=F64, device="cpu", form="npz"):
    path = smpl_files["npz"] if form == "npz" else write_model(smpl_files["folder"], form)
    return SMPLABody(path, smpl_files["kid_path"], device=device, dtype=dtype, keypoint_vertex_ids=VERTEX_IDS)


def random_inputs(batch: int, n_bones: int, n_shape: int, dtype=F64, seed: int = 0):
    gen = torch.Generator().manual_seed(seed)
    shape = 0.5 * torch.randn(1, n_shape, generator=gen, dtype=F64)
    orient = 0.4 * torch.randn(batch, 3, generator=gen, dtype=F64)
    transl = torch.randn(batch, 3, generator=gen, dtype=F64)
    pose = 0.3 * torch.randn(batch, n_bones, 3, generator=gen, dtype=F64)
    return tuple(t.to(dtype) for t in (shape, orient, transl, pose))


# --- SMPL-A: reading files ---------------------------------------------------------------------


@pytest.mark.parametrize("form", ["npz", "plain", "sparse", "chumpy0", "chumpy2", "official"])
def test_every_file_form_reads_the_same_model(smpl_files, form):
    arrays = smpl_files["arrays"]
    path = smpl_files["npz"] if form == "npz" else write_model(smpl_files["folder"], form)
    assert "chumpy" not in sys.modules  # the fake chumpy was only there while writing
    data = read_smpl_model(path)
    np.testing.assert_array_equal(data.v_template, arrays["v_template"])
    np.testing.assert_array_equal(data.shapedirs, arrays["shapedirs"])
    np.testing.assert_array_equal(data.posedirs, arrays["posedirs"])
    np.testing.assert_array_equal(data.j_regressor, arrays["J_regressor"])
    np.testing.assert_array_equal(data.weights, arrays["weights"])
    np.testing.assert_array_equal(data.faces, arrays["f"].astype(np.int64))
    assert data.parents == SMPL_PARENTS
    assert "chumpy" not in sys.modules


def _broken(mutate):
    arrays = dict(synthetic_smpl()[0])
    mutate(arrays)
    return arrays


def _drop(key):
    return lambda a: a.pop(key)


def _set(key, value):
    return lambda a: a.__setitem__(key, value(a) if callable(value) else value)


@pytest.mark.parametrize(
    "mutate, expected",
    [
        (_drop("posedirs"), ["missing key(s) posedirs"]),
        (_set("shapedirs", lambda a: a["shapedirs"][:, :, :5]), ["fewer than the 10 betas"]),
        (
            lambda a: (a.__setitem__("posedirs", a["posedirs"][:, :, :100]), a.__setitem__("weights", a["weights"][:, :20])),
            ["posedirs has shape (96, 3, 100)", "weights has shape (96, 20)"],
        ),
        (_set("v_template", lambda a: a["v_template"][:, :2]), ["v_template has shape (96, 2)"]),
        (_set("kintree_table", lambda a: a["kintree_table"][:, :23]), ["has 23 joints; an SMPL body has 24"]),
        (_set("kintree_table", lambda a: a["kintree_table"][:, ::-1].copy()), ["kintree_table"]),
        (_set("f", lambda a: a["f"].astype(np.int64) + 1000), ["f refers to vertices outside"]),
        (_set("weights", lambda a: 2 * a["weights"]), ["weights rows must sum to 1"]),
        (_set("J_regressor", lambda a: np.full_like(a["J_regressor"], np.nan)), ["J_regressor holds non-finite"]),
        (_set("shapedirs", "not an array"), ["shapedirs holds a str"]),
    ],
)
def test_malformed_model_arrays_are_named(tmp_path, mutate, expected):
    path = write_model(tmp_path, "plain", _broken(mutate))
    with pytest.raises(ModelFileError) as info:
        read_smpl_model(path)
    assert info.value.file == str(path)
    for text in expected:
        assert text in info.value.problem


def test_unreadable_and_missing_files_are_named(tmp_path):
    cases = {
        tmp_path / "absent.pkl": "does not exist",
        tmp_path / "model.txt": "an SMPL model file is .pkl or .npz",
        tmp_path / "garbage.pkl": "is not a readable pickle",
        tmp_path / "list.pkl": "holds a list, not the dictionary",
        tmp_path / "garbage.npz": "is not a readable .npz archive",
    }
    (tmp_path / "model.txt").write_text("v 0 0 0\n")
    (tmp_path / "garbage.pkl").write_bytes(b"\x00\x01 this is not a pickle")
    (tmp_path / "list.pkl").write_bytes(pickle.dumps([1, 2, 3]))
    (tmp_path / "garbage.npz").write_bytes(b"PK\x03\x04 broken zip")
    for path, text in cases.items():
        with pytest.raises(ModelFileError) as info:
            read_smpl_model(path)
        assert info.value.file == str(path) and text in info.value.problem, (path, info.value.problem)


def test_npz_with_pickled_objects_is_refused(tmp_path):
    arrays = dict(synthetic_smpl()[0])
    arrays.pop("bs_style")
    arrays["J_regressor"] = np.array([scipy.sparse.csc_matrix(arrays["J_regressor"])], dtype=object)
    path = tmp_path / "objects.npz"
    np.savez(path, **arrays)
    with pytest.raises(ModelFileError, match="J_regressor is stored as Python objects"):
        read_smpl_model(path)


class _RunsACommand:
    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        import os

        return os.system, (f"touch {self.marker}",)


def test_pickle_with_a_forbidden_global_runs_nothing(tmp_path):
    marker = tmp_path / "ran"
    arrays = dict(synthetic_smpl()[0])
    arrays["extra"] = _RunsACommand(marker)
    path = tmp_path / "hostile.pkl"
    path.write_bytes(pickle.dumps(arrays, protocol=2))
    with pytest.raises(ModelFileError) as info:
        read_smpl_model(path)
    assert info.value.file == str(path)
    assert "system, which a model file may not" in info.value.problem
    assert not marker.exists()


def test_chumpy_expression_is_refused_with_its_name(tmp_path, monkeypatch):
    arrays = dict(synthetic_smpl()[0])
    with monkeypatch.context() as mp:
        _fake_chumpy_modules(mp)
        arrays["shapedirs"] = _FakeChumpyExpression(arrays["shapedirs"])
        path = tmp_path / "expression.pkl"
        path.write_bytes(pickle.dumps(arrays, protocol=2))
    with pytest.raises(ModelFileError, match=r"chumpy expression \(chumpy\.ch_ops\.add\)"):
        read_smpl_model(path)


def test_kid_template_problems_are_named(smpl_files, tmp_path):
    npz = smpl_files["npz"]
    wrong_shape = tmp_path / "short.npy"
    np.save(wrong_shape, smpl_files["kid"][:10])
    pickled = tmp_path / "objects.npy"
    np.save(pickled, np.array([{"a": 1}], dtype=object), allow_pickle=True)
    cases = {tmp_path / "absent.npy": "does not exist", wrong_shape: "(96, 3)", pickled: "is not a readable .npy array"}
    for path, text in cases.items():
        with pytest.raises(ModelFileError) as info:
            SMPLABody(npz, path, keypoint_vertex_ids=VERTEX_IDS)
        assert info.value.file == str(path) and text in info.value.problem, info.value.problem


def test_keypoint_vertices_must_be_given_for_a_non_smpl_mesh(smpl_files):
    with pytest.raises(ModelFileError, match="96 vertices, not SMPL's 6890: pass keypoint_vertex_ids"):
        SMPLABody(smpl_files["npz"], smpl_files["kid_path"])
    partial = {k: v for k, v in VERTEX_IDS.items() if k != "nose"} | {"chin": 3, "left_eye": 500}
    with pytest.raises(ConfigError) as info:
        SMPLABody(smpl_files["npz"], smpl_files["kid_path"], keypoint_vertex_ids=partial)
    assert "missing nose" in str(info.value) and "unknown chin" in str(info.value) and "left_eye" in str(info.value)


def test_keypoint_tables_cover_the_23_keypoints_once():
    assert set(KEYPOINT_JOINTS) | set(SMPL_KEYPOINT_VERTEX_IDS) == set(KEYPOINT_NAMES)
    assert not set(KEYPOINT_JOINTS) & set(SMPL_KEYPOINT_VERTEX_IDS)
    assert KEYPOINT_JOINTS == COCO_FROM_SMPL_JOINT


# --- SMPL-A: the forward -----------------------------------------------------------------------


def test_forward_matches_the_numpy_reference(smpl_files):
    body = make_body(smpl_files)
    shape, orient, transl, pose = random_inputs(2, 23, 11)
    shape[0, -1] = 0.7
    out = body.pose(shape, orient, transl, pose, vertices=True)
    fast = body.pose(shape, orient, transl, pose)
    for b in range(2):
        verts, joints, keypoints = reference_forward(
            smpl_files["arrays"], smpl_files["kid"], shape[0].numpy(), orient[b].numpy(), pose[b].numpy(), transl[b].numpy()
        )
        np.testing.assert_allclose(out.vertices[b].numpy(), verts, atol=1e-12)
        np.testing.assert_allclose(out.joints[b].numpy(), joints, atol=1e-12)
        np.testing.assert_allclose(out.keypoints[b].numpy(), keypoints, atol=1e-12)
        np.testing.assert_allclose(fast.keypoints[b].numpy(), keypoints, atol=1e-12)
        np.testing.assert_allclose(fast.joints[b].numpy(), joints, atol=1e-12)


@pytest.mark.parametrize("form", ["plain", "sparse", "chumpy2", "official"])
def test_pickled_forms_give_the_npz_forward(smpl_files, form):
    inputs = random_inputs(2, 23, 11, seed=3)
    reference = make_body(smpl_files).pose(*inputs, vertices=True)
    other = make_body(smpl_files, form=form).pose(*inputs, vertices=True)
    assert torch.equal(reference.vertices, other.vertices) and torch.equal(reference.keypoints, other.keypoints)


def test_rest_pose_is_template_plus_shape_blend(smpl_files):
    body = make_body(smpl_files)
    arrays, kid = smpl_files["arrays"], smpl_files["kid"]
    rng = np.random.default_rng(5)
    betas, alpha = rng.normal(size=10), 0.4
    shape = torch.tensor(np.append(betas, alpha))[None]
    zeros = torch.zeros(1, 3, dtype=F64)
    out = body.pose(shape, zeros, zeros, torch.zeros(1, 23, 3, dtype=F64), vertices=True)
    kid_direction = (kid - kid.mean(0)) - arrays["v_template"]
    expected = arrays["v_template"] + np.einsum("vdk,k->vd", arrays["shapedirs"], betas) + alpha * kid_direction
    np.testing.assert_allclose(out.vertices[0].numpy(), expected, atol=1e-13)
    np.testing.assert_allclose(out.joints[0].numpy(), arrays["J_regressor"] @ expected, atol=1e-13)


def test_alpha_one_is_the_centred_kid_template_and_zero_the_adult(smpl_files):
    body = make_body(smpl_files)
    kid, template = smpl_files["kid"], smpl_files["arrays"]["v_template"]
    np.testing.assert_allclose(body.rest_vertices(body.initial_shape())[0].numpy(), kid - kid.mean(0), atol=1e-13)
    np.testing.assert_allclose(body.rest_vertices(body.initial_shape(alpha=0.0))[0].numpy(), template, atol=1e-13)


def test_alpha_moves_the_pelvis_and_is_not_clamped(smpl_files):
    body = make_body(smpl_files)
    zeros = torch.zeros(1, 3, dtype=F64)
    rest_pose = torch.zeros(1, 23, 3, dtype=F64)
    pelvis = {a: body.pose(body.initial_shape(alpha=a), zeros, zeros, rest_pose).joints[0, 0] for a in (-0.5, 0.0, 1.0, 2.0)}
    assert (pelvis[1.0] - pelvis[0.0]).norm() > 0.1  # metres: the kid's pelvis is elsewhere
    kid, arrays = smpl_files["kid"], smpl_files["arrays"]
    kid_pelvis = arrays["J_regressor"][0] @ (kid - kid.mean(0))
    np.testing.assert_allclose(pelvis[1.0].numpy(), kid_pelvis, atol=1e-13)
    # Linear in alpha beyond [0, 1]: nothing clamps it.
    for a in (-0.5, 2.0):
        assert torch.allclose(pelvis[a], pelvis[0.0] + a * (pelvis[1.0] - pelvis[0.0]), atol=1e-13)
    heights = [float(body.height(body.initial_shape(alpha=a))[0]) for a in (0.0, 1.0, 2.0)]
    assert heights[0] > heights[1] > heights[2]


def test_one_rotated_joint_moves_only_its_children(smpl_files):
    body = make_body(smpl_files)
    arrays = smpl_files["arrays"]
    shape = body.initial_shape(alpha=0.3)
    zeros = torch.zeros(1, 3, dtype=F64)
    still = body.pose(shape, zeros, zeros, torch.zeros(1, 23, 3, dtype=F64), vertices=True)
    pose = torch.zeros(1, 23, 3, dtype=F64)
    pose[0, L_KNEE - 1] = torch.tensor([0.9, 0.0, 0.0], dtype=F64)
    bent = body.pose(shape, zeros, zeros, pose, vertices=True)

    subtree = {L_KNEE, L_ANKLE, L_FOOT}
    moved = (bent.joints - still.joints)[0].norm(dim=1) > 1e-9
    assert {int(j) for j in torch.nonzero(moved)} == subtree - {L_KNEE}  # the knee turns about itself
    knee = still.joints[0, L_KNEE]
    rot = torch.tensor(Rotation.from_rotvec([0.9, 0.0, 0.0]).as_matrix())
    assert torch.allclose(bent.joints[0, L_ANKLE], knee + rot @ (still.joints[0, L_ANKLE] - knee), atol=1e-12)

    # Vertices skinned to no joint of the subtree move by their pose-corrective offset only.
    feature = np.zeros(207)
    feature[(L_KNEE - 1) * 9 : L_KNEE * 9] = (rot.numpy() - np.eye(3)).ravel()
    outside = arrays["weights"][:, sorted(subtree)].sum(1) == 0
    assert outside.sum() > N_VERTS // 2
    corrective = arrays["posedirs"] @ feature
    np.testing.assert_allclose((bent.vertices - still.vertices)[0].numpy()[outside], corrective[outside], atol=1e-12)
    assert np.abs((bent.vertices - still.vertices)[0].numpy()[~outside] - corrective[~outside]).max() > 1e-3


def test_height_is_the_vertical_extent_of_the_shaped_rest_mesh(smpl_files):
    body = make_body(smpl_files)
    shapes = torch.tensor(np.random.default_rng(2).normal(size=(3, 11)))
    expected = []
    for s in shapes.numpy():
        verts, _, _ = reference_forward(smpl_files["arrays"], smpl_files["kid"], s, np.zeros(3), np.zeros((23, 3)), np.zeros(3))
        expected.append(verts[:, 1].max() - verts[:, 1].min())
    np.testing.assert_allclose(body.height(shapes).numpy(), expected, atol=1e-13)


def test_smpl_gradcheck_float64_through_betas_alpha_pose_translation(smpl_files):
    body = make_body(smpl_files)
    inputs = [t.requires_grad_(True) for t in random_inputs(2, 23, 11, seed=7)]

    def full(shape, orient, transl, pose):
        out = body.pose(shape, orient, transl, pose, vertices=True)
        return out.keypoints, out.vertices

    def fast(shape, orient, transl, pose):
        return body.pose(shape, orient, transl, pose).keypoints

    # Fast mode compares the Jacobian along random directions: a wrong entry still shows, and
    # the 24-joint chain is not differentiated once per output.
    assert torch.autograd.gradcheck(fast, inputs, fast_mode=True)
    assert torch.autograd.gradcheck(full, inputs, fast_mode=True)
    assert torch.autograd.gradcheck(body.height, (inputs[0],))


def test_float32_matches_float64(smpl_files):
    inputs = random_inputs(3, 23, 11, seed=11)
    ref = make_body(smpl_files, dtype=F64).pose(*inputs, vertices=True)
    low = make_body(smpl_files, dtype=torch.float32).pose(*(t.float() for t in inputs), vertices=True)
    assert low.keypoints.dtype == torch.float32
    for a, b in ((ref.keypoints, low.keypoints), (ref.joints, low.joints), (ref.vertices, low.vertices)):
        assert (a - b.double()).abs().max() < 2e-6


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_cuda_matches_cpu(smpl_files):
    inputs = random_inputs(3, 23, 11, seed=13)
    cpu = make_body(smpl_files).pose(*inputs, vertices=True)
    gpu_body = make_body(smpl_files, device="cuda")
    gpu = gpu_body.pose(*(t.cuda() for t in inputs), vertices=True)
    assert gpu.vertices.device.type == "cuda"
    for a, b in ((cpu.keypoints, gpu.keypoints), (cpu.joints, gpu.joints), (cpu.vertices, gpu.vertices)):
        assert torch.allclose(a, b.cpu(), atol=1e-10)


# --- the factory --------------------------------------------------------------------------------


def test_factory_builds_smpl_a_and_refuses_bad_requests(smpl_files, tmp_path):
    official = write_model(tmp_path, "official")
    with pytest.raises(ModelFileError, match="pass keypoint_vertex_ids"):
        load_body_model("smpl-a", model_path=official, kid_template_path=smpl_files["kid_path"])
    with pytest.raises(ConfigError, match="needs model_path and kid_template_path"):
        load_body_model("smpl-a")
    with pytest.raises(ConfigError, match="needs kid_template_path"):
        load_body_model("smpl-a", model_path=official)
    with pytest.raises(ConfigError, match="embedded"):
        load_body_model("anny", model_path=official)
    with pytest.raises(ConfigError, match="unknown body model"):
        load_body_model("smplx")  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="float32 or float64"):
        load_body_model("anny", dtype=torch.float16)
    with pytest.raises(ModelFileError) as info:
        load_body_model("smpl-a", model_path=tmp_path / "nope.pkl", kid_template_path=smpl_files["kid_path"])
    assert info.value.file == str(tmp_path / "nope.pkl")


def test_factory_builds_smpl_a_on_an_smpl_sized_mesh_with_the_standard_vertex_ids(tmp_path):
    # SMPL's 6,890 vertices, each skinned rigidly to one joint: keypoints must be vertices 332, 2800, ...
    rng = np.random.default_rng(4)
    owner = np.arange(6890) % 24
    v_template = JOINT_LAYOUT[owner] + rng.normal(0.0, 0.03, (6890, 3))
    regressor = scipy.sparse.csc_matrix((owner[None] == np.arange(24)[:, None]) / np.bincount(owner)[:, None])
    arrays = {
        "v_template": v_template,
        "shapedirs": rng.normal(0.0, 0.01, (6890, 3, 10)),
        "posedirs": np.zeros((6890, 3, 207)),
        "J_regressor": regressor.toarray(),
        "weights": np.eye(24)[owner],
        "kintree_table": np.array([[4294967295] + list(SMPL_PARENTS[1:]), list(range(24))]),
        "f": np.array([[0, 1, 2]]),
    }
    np.savez_compressed(tmp_path / "SMPL_NEUTRAL.npz", **arrays)
    np.save(tmp_path / "smpl_kid_template.npy", 0.6 * v_template)
    body = load_body_model(
        "smpl-a", model_path=tmp_path / "SMPL_NEUTRAL.npz", kid_template_path=tmp_path / "smpl_kid_template.npy", dtype=F64
    )
    assert isinstance(body, SMPLABody) and body.dtype == F64 and body.n_vertices == 6890
    out = body.pose(*random_inputs(2, 23, 11, seed=9), vertices=True)
    for name, vertex in {"nose": 332, "left_eye": 2800, "right_ear": 4071, "left_heel": 3387, "right_big_toe": 6617}.items():
        assert torch.equal(out.keypoints[:, KEYPOINT_NAMES.index(name)], out.vertices[:, vertex])
    assert torch.equal(out.keypoints[:, KEYPOINT_NAMES.index("right_wrist")], out.joints[:, 21])


def test_registry_is_the_one_way_to_build_a_body_model():
    from anonymizer.fit.body import build_body
    from anonymizer.fit.config import FitConfig

    assert set(BODY_MODELS) == {"anny", "smpl-a"}
    anny = load_body_model("anny", dtype=F64)
    assert anny.name == "anny" and isinstance(anny, BodyModel) and anny.dtype == F64
    # The fit, the render, the audit and the package build theirs from a fit config, through it.
    assert type(build_body(FitConfig())) is type(anny)
    with pytest.raises(ConfigError, match="choose 'anny' or 'smpl-a'"):
        load_body_model("smplx")  # type: ignore[arg-type]


# --- one conformance suite for every backend --------------------------------------------------


class BodyModelConformance:
    """What every :class:`BodyModel` must do. Subclasses provide a ``body`` fixture."""

    keypoint_tolerance_m = 1e-9  # fast path (keypoint inputs only) against the full mesh

    def inputs(self, body, batch=3, seed=0):
        _, orient, transl, pose = random_inputs(batch, len(body.pose_bones), len(body.shape_labels), dtype=body.dtype, seed=seed)
        return body.initial_shape(), orient, transl, pose

    def test_is_a_body_model(self, body):
        assert isinstance(body, BodyModel)
        assert body.initial_shape().shape == (1, len(body.shape_labels))
        # pose() is the one way to pose it: no second, untyped call that returns a dictionary.
        assert not callable(body) and not hasattr(body, "forward")

    def test_output_shapes_dtype_and_device(self, body):
        out = body.pose(*self.inputs(body), vertices=True)
        assert isinstance(out, BodyOutput)
        assert out.keypoints.shape == (3, 23, 3) and out.joints.shape[0] == 3 and out.joints.shape[2] == 3
        assert out.vertices is not None and out.vertices.shape[0] == 3 and out.vertices.shape[2] == 3
        assert int(body.faces.max()) < out.vertices.shape[1] and body.faces.dtype == torch.int64
        for t in (out.keypoints, out.joints, out.vertices):
            assert t.dtype == body.dtype and t.device == body.device and torch.isfinite(t).all()
        assert body.pose(*self.inputs(body)).vertices is None

    def test_fast_path_matches_full_mesh(self, body):
        inputs = self.inputs(body)
        full, fast = body.pose(*inputs, vertices=True), body.pose(*inputs)
        assert (full.keypoints - fast.keypoints).norm(dim=-1).max() < self.keypoint_tolerance_m
        assert torch.allclose(full.joints, fast.joints)

    def test_frames_are_independent_and_translation_shifts_everything(self, body):
        shape, orient, transl, pose = self.inputs(body)
        batch = body.pose(shape, orient, transl, pose, vertices=True)
        single = body.pose(shape, orient[1:2], transl[1:2], pose[1:2], vertices=True)
        assert torch.allclose(batch.vertices[1:2], single.vertices, atol=1e-5)
        moved = body.pose(shape, orient, transl + 0.5, pose, vertices=True)
        assert torch.allclose(moved.vertices, batch.vertices + 0.5, atol=1e-5)
        assert torch.allclose(moved.keypoints, batch.keypoints + 0.5, atol=1e-5)

    def test_gradients_reach_every_input(self, body):
        shape, orient, transl, pose = (t.clone().requires_grad_(True) for t in self.inputs(body))
        body.pose(shape, orient, transl, pose).keypoints.square().sum().backward()
        for t in (shape, orient, transl, pose):
            assert t.grad is not None and torch.isfinite(t.grad).all() and t.grad.abs().sum() > 0
        height_shape = body.initial_shape().requires_grad_(True)
        body.height(height_shape).sum().backward()
        assert height_shape.grad.abs().sum() > 0

    def test_keypoints_gradcheck_float64(self, body):
        if body.dtype != F64:
            pytest.skip("finite differences need float64")
        shape, orient, transl, pose = self.inputs(body, batch=2, seed=5)
        shape = shape + 0.013  # off the anchors of piecewise-linear shape spaces (anny's phenotype)
        inputs = [t.clone().requires_grad_(True) for t in (shape, orient, transl, pose)]
        assert torch.autograd.gradcheck(lambda *a: body.pose(*a).keypoints, inputs, fast_mode=True)

    def test_camera_facing_orient_stands_the_body_up_facing_the_camera(self, body):
        shape = body.initial_shape()
        orient = body.camera_facing_orient(1)
        pose = torch.zeros(1, len(body.pose_bones), 3, dtype=body.dtype)
        kp = body.pose(shape, orient, torch.tensor([[0.0, 0.0, 3.0]], dtype=body.dtype), pose).keypoints[0]
        nose, l_ankle, l_hip = (KEYPOINT_NAMES.index(n) for n in ("nose", "left_ankle", "left_hip"))
        assert kp[nose, 1] < kp[l_ankle, 1]  # head above the feet (camera y points down)
        assert kp[nose, 2] < kp[l_hip, 2]  # nose nearer the camera than the hips
        assert float(body.height(shape)[0]) > 0.3


class TestSMPLAConformance(BodyModelConformance):
    keypoint_tolerance_m = 1e-12

    @pytest.fixture(scope="class", params=[torch.float32, torch.float64], ids=["f32", "f64"])
    def body(self, smpl_files, request):
        return make_body(smpl_files, dtype=request.param)


# --- anny --------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def anny64():
    return load_body_model("anny", dtype=F64)


class TestAnnyConformance(BodyModelConformance):
    keypoint_tolerance_m = 5e-4  # the fast path keeps 99.5 % of each keypoint's regressor mass

    @pytest.fixture(scope="class")
    def body(self, anny64):
        return anny64


def test_anny_protocol_forward_matches_annys_own_forward(anny64):
    body = anny64
    assert body.keypoint_labels == list(KEYPOINT_NAMES)
    shape = torch.tensor([[0.5, 0.27, 0.5, 0.5, 0.5, 0.5]], dtype=F64)
    orient = body.camera_facing_orient(2)
    transl = torch.tensor([[0.0, 0.0, 3.0], [0.1, 0.2, 2.5]], dtype=F64)
    pose = torch.zeros(2, len(body.pose_bones), 3, dtype=F64)
    pose[1, body.pose_bones.index("lowerleg01.L"), 0] = 0.8
    pose[1, body.pose_bones.index("upperarm01.R"), 2] = -0.6
    out = body.pose(shape, orient, transl, pose, vertices=True)

    # anny's own forward (its own skinning) on the same per-bone transforms.
    model = body._model
    own = model(pose_parameters=body._delta_transforms(orient, transl, pose), phenotype_kwargs=shape.expand(2, -1))
    assert (out.vertices - own["vertices"]).abs().max() < 1e-9
    assert (out.joints - own["bone_poses"][..., :3, 3]).abs().max() < 1e-9
    assert torch.allclose(out.keypoints, torch.einsum("kv,bvd->bkd", body._regressor_dense, own["vertices"]), atol=1e-9)


def test_anny_initial_shape_is_a_six_year_old(anny64):
    from anonymizer.body.anny_model import age_param_to_years

    shape = anny64.initial_shape()
    assert float(age_param_to_years(shape[0, anny64.shape_labels.index("age")])) == pytest.approx(6.0)
    assert float(age_param_to_years(anny64.initial_shape(age_years=2.0)[0, 1])) == pytest.approx(2.0)
    others = [i for i, label in enumerate(anny64.shape_labels) if label != "age"]
    assert torch.all(shape[0, others] == 0.5)
