"""SMPL-A: the SMPL body with AGORA's kid shape direction, from files the user supplies.

SMPL's model files are under the Max Planck licence, so none ships here: the user points
:class:`SMPLABody` at an SMPL-format model (``.pkl``, the official chumpy-pickled files included,
or ``.npz``) and at AGORA's kid template (``.npy``, the SMIL template in SMPL topology). The
forward is this project's own (:mod:`anonymizer.body.lbs`).

Reading the official ``.pkl`` needs no chumpy: a restricted unpickler resolves only numpy arrays,
scipy sparse matrices and chumpy's leaf array class, which it replaces by a stand-in that keeps
the stored array. Any other global in the pickle stops the load, so a model file cannot make the
loader call anything else.

**The kid shape direction** (the 11th shape parameter, ``alpha``) is AGORA's (Patel et al.,
CVPR 2021), as the AGORA release of the SMPL-X package builds it (``SMPL.__init__`` with
``age="kid"``) and as BEV/ROMP do (``smpla_shapedirs`` in simple_romp's SMPL converter), whose
SMPL-A AionHMR fits::

    kid_direction = (T_kid - mean_v(T_kid)) - T_adult        # (V, 3)
    v_shaped = T_adult + S @ beta + alpha * kid_direction

Only the kid template is centred on its vertex mean; the adult template is used as stored. With
``beta = 0`` and ``alpha = 1`` the rest mesh is the centred kid template; alpha is not clamped
(values beyond [0, 1] extrapolate). Joints are regressed from the shaped mesh, so alpha also moves
every joint, the pelvis (the root, about which ``global_orient`` turns) included.
"""

from __future__ import annotations

import importlib
import logging
import pickle
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from anonymizer.body.interface import KEYPOINT_NAMES, BodyOutput
from anonymizer.body.lbs import articulate, batch_rodrigues, blend_shapes, regress_joints
from anonymizer.core.errors import ConfigError, ModelFileError

logger = logging.getLogger(__name__)

SMPL_JOINT_NAMES: tuple[str, ...] = (
    "pelvis", "left_hip", "right_hip", "spine1", "left_knee", "right_knee", "spine2",
    "left_ankle", "right_ankle", "spine3", "left_foot", "right_foot", "neck",
    "left_collar", "right_collar", "head", "left_shoulder", "right_shoulder",
    "left_elbow", "right_elbow", "left_wrist", "right_wrist", "left_hand", "right_hand",
)  # fmt: skip
SMPL_VERTEX_COUNT = 6890
NUM_BETAS = 10

# COCO limb points are SMPL's own joints. SMPL's hip joints sit a few centimetres inside and
# above where COCO annotators mark hips; that is the convention every public SMPL->COCO map uses.
KEYPOINT_JOINTS: dict[str, int] = {
    "left_shoulder": 16, "right_shoulder": 17, "left_elbow": 18, "right_elbow": 19,
    "left_wrist": 20, "right_wrist": 21, "left_hip": 1, "right_hip": 2,
    "left_knee": 4, "right_knee": 5, "left_ankle": 7, "right_ankle": 8,
}  # fmt: skip

# Face and foot points are single SMPL vertices: the standard ids of the public SMPL->COCO /
# OpenPose-25 mappings (SMPL-X package ``vertex_ids["smplh"]``, also used by SPIN, VIBE and ROMP).
SMPL_KEYPOINT_VERTEX_IDS: dict[str, int] = {
    "nose": 332, "left_eye": 2800, "right_eye": 6260, "left_ear": 583, "right_ear": 4071,
    "left_big_toe": 3216, "right_big_toe": 6617, "left_small_toe": 3226, "right_small_toe": 6624,
    "left_heel": 3387, "right_heel": 6787,
}  # fmt: skip

# Render regions of SMPL's joints (a vertex's region is its heaviest joint's), as anny's bones map.
_SMPL_JOINT_REGIONS: dict[str, str] = {
    "neck": "head", "head": "head",
    "left_collar": "upper_arms", "right_collar": "upper_arms", "left_shoulder": "upper_arms", "right_shoulder": "upper_arms",
    "left_elbow": "hands", "right_elbow": "hands", "left_wrist": "hands", "right_wrist": "hands",
    "left_hand": "hands", "right_hand": "hands",
    "left_ankle": "feet", "right_ankle": "feet", "left_foot": "feet", "right_foot": "feet",
}  # fmt: skip

REQUIRED_KEYS: tuple[str, ...] = ("v_template", "shapedirs", "posedirs", "J_regressor", "weights", "kintree_table", "f")
MODEL_SUFFIXES = (".pkl", ".npz")

# Rotation (pi about x) from SMPL's body frame (y up, facing +z) to a camera frame (y down,
# z forward) in which the body stands upright facing the camera.
_CAMERA_FACING_ROTVEC = (np.pi, 0.0, 0.0)


# ---------------------------------------------------------------------------------------------
# Reading model files


class _ChumpyArray:
    """Stand-in for ``chumpy.ch.Ch``: keeps the pickled state and exposes the array it stores.

    A leaf ``Ch`` pickles its ``__dict__``, with the value under ``x``; derived chumpy
    expressions are other classes, which the unpickler refuses.
    """

    state: dict[str, Any]

    def __setstate__(self, state: Any) -> None:
        self.state = state if isinstance(state, dict) else {}

    @property
    def array(self) -> np.ndarray:
        if "x" not in self.state:
            raise ValueError("a chumpy object without a stored array")
        return np.asarray(self.state["x"])


def _safe_reconstructor(cls: type, base: type, state: Any) -> object:
    """``copyreg._reconstructor`` (protocols 0 and 1) limited to plain objects of allowed classes."""
    if base is not object or state is not None:
        raise pickle.UnpicklingError(f"refers to a reconstruction of {cls.__name__} from {base.__name__}, which is not allowed")
    return object.__new__(cls)


def _latin1_encode(text: str, encoding: str = "utf-8") -> bytes:
    """``_codecs.encode`` as Python 3 pickles bytes under protocols 0-2, for strings only."""
    if not isinstance(text, str) or encoding not in ("latin1", "latin-1"):
        raise pickle.UnpicklingError("refers to _codecs.encode with arguments a model file does not need")
    return text.encode("latin1")


def _numpy_attr(module: str, name: str) -> Any:
    return getattr(importlib.import_module(module), name)


def _sparse_class(name: str) -> Any:
    import scipy.sparse

    return getattr(scipy.sparse, name)


def _allowed_globals() -> dict[tuple[str, str], Any]:
    """Every (module, name) a SMPL model pickle may refer to, written by Python 2 or 3."""
    allowed: dict[tuple[str, str], Any] = {
        ("chumpy.ch", "Ch"): _ChumpyArray,
        ("copy_reg", "_reconstructor"): _safe_reconstructor,
        ("copyreg", "_reconstructor"): _safe_reconstructor,
        ("__builtin__", "object"): object,
        ("builtins", "object"): object,
        ("__builtin__", "set"): set,
        ("builtins", "set"): set,
        ("__builtin__", "frozenset"): frozenset,
        ("builtins", "frozenset"): frozenset,
        ("_codecs", "encode"): _latin1_encode,
        ("numpy", "ndarray"): np.ndarray,
        ("numpy", "dtype"): np.dtype,
    }
    for core in ("numpy.core", "numpy._core"):
        allowed[(f"{core}.multiarray", "_reconstruct")] = (f"{core}.multiarray", "_reconstruct")
        allowed[(f"{core}.multiarray", "scalar")] = (f"{core}.multiarray", "scalar")
        allowed[(f"{core}.numeric", "_frombuffer")] = (f"{core}.numeric", "_frombuffer")
    for fmt in ("csc", "csr", "coo"):
        for module in ("scipy.sparse", f"scipy.sparse.{fmt}", f"scipy.sparse._{fmt}"):
            for kind in ("matrix", "array"):
                allowed[(module, f"{fmt}_{kind}")] = f"{fmt}_{kind}"
    return allowed


class _RestrictedUnpickler(pickle.Unpickler):
    """Resolves only the globals of :func:`_allowed_globals`; imports nothing else."""

    _allowed = _allowed_globals()

    def find_class(self, module: str, name: str) -> Any:
        target = self._allowed.get((module, name))
        if target is None:
            if module.split(".")[0] == "chumpy":
                raise pickle.UnpicklingError(
                    f"holds a chumpy expression ({module}.{name}), not a stored array; "
                    "only chumpy.ch.Ch arrays can be read without chumpy"
                )
            raise pickle.UnpicklingError(
                f"refers to {module}.{name}, which a model file may not "
                "(allowed: numpy arrays, scipy sparse matrices, chumpy arrays)"
            )
        if isinstance(target, tuple):
            return _numpy_attr(*target)
        if isinstance(target, str):
            return _sparse_class(target)
        return target


def _to_array(value: Any) -> np.ndarray:
    """A model-file value as a numeric numpy array (chumpy and sparse matrices densified)."""
    if isinstance(value, _ChumpyArray):
        value = value.array
    elif hasattr(value, "toarray") and type(value).__module__.startswith("scipy.sparse"):
        value = value.toarray()
    if not isinstance(value, np.ndarray):
        raise ValueError(f"holds a {type(value).__name__}, not an array")
    if value.dtype == object or not (np.issubdtype(value.dtype, np.number) or value.dtype == bool):
        raise ValueError(f"holds {value.dtype} values, not numbers")
    return value


def _read_pickle(path: Path) -> dict[str, Any]:
    try:
        with path.open("rb") as handle:
            # latin1: the official files were pickled by Python 2; it maps their byte strings 1:1.
            content = _RestrictedUnpickler(handle, encoding="latin1").load()
    except pickle.UnpicklingError as exc:
        message = str(exc)
        if message.startswith(("refers to", "holds a chumpy")):
            raise ModelFileError(path, f"not loaded: the pickle {message}") from exc
        raise ModelFileError(path, f"is not a readable pickle ({message})") from exc
    except OSError as exc:
        raise ModelFileError(path, f"cannot be read ({exc.strerror or exc})") from exc
    except Exception as exc:  # noqa: BLE001 - arbitrary bytes make the unpickler fail in any way
        raise ModelFileError(path, f"is not a readable pickle ({type(exc).__name__}: {exc})") from exc
    if not isinstance(content, dict):
        raise ModelFileError(path, f"holds a {type(content).__name__}, not the dictionary of an SMPL model")
    return content


def _read_npz(path: Path) -> dict[str, Any]:
    try:
        archive = np.load(path, allow_pickle=False)
    except OSError as exc:
        raise ModelFileError(path, f"cannot be read ({exc.strerror or exc})") from exc
    except Exception as exc:  # noqa: BLE001 - np.load reports a bad archive through many types
        raise ModelFileError(path, f"is not a readable .npz archive ({type(exc).__name__}: {exc})") from exc
    if not hasattr(archive, "files"):
        raise ModelFileError(path, "holds a single array, not an .npz archive of named arrays")
    content: dict[str, Any] = {}
    with archive:
        for key in archive.files:
            if key not in REQUIRED_KEYS:
                continue
            try:
                content[key] = archive[key]
            except ValueError as exc:
                raise ModelFileError(path, f"{key} is stored as Python objects, which are not loaded ({exc})") from exc
            except Exception as exc:  # noqa: BLE001 - a damaged member fails in zipfile or numpy
                raise ModelFileError(path, f"{key} cannot be read ({type(exc).__name__}: {exc})") from exc
    return content


@dataclass(frozen=True)
class SMPLModelData:
    """The arrays of one SMPL-format model file, validated, float64 (SMPL's units: metres)."""

    v_template: np.ndarray  # (V, 3)
    shapedirs: np.ndarray  # (V, 3, K)
    posedirs: np.ndarray  # (V, 3, (J - 1) * 9)
    j_regressor: np.ndarray  # (J, V), dense
    weights: np.ndarray  # (V, J)
    parents: tuple[int, ...]  # (J,), -1 for the root
    faces: np.ndarray  # (F, 3) int64


def _parents_from_kintree(kintree: np.ndarray) -> tuple[tuple[int, ...], str | None]:
    """Column-index parents from SMPL's (2, J) table of (parent id, joint id); a problem or None."""
    ids = [int(i) for i in kintree[1]]
    if len(set(ids)) != len(ids):
        return (), "kintree_table repeats a joint id in its second row"
    column = {joint_id: col for col, joint_id in enumerate(ids)}
    # The root's parent is whatever id is not a joint (the official files store 2**32 - 1).
    parents = tuple(column.get(int(p), -1) for p in kintree[0])
    roots = [j for j, p in enumerate(parents) if p < 0]
    if roots != [0]:
        return (), f"kintree_table must have one root, in column 0 (found roots at columns {roots})"
    late = [j for j, p in enumerate(parents) if p >= j]
    if late:
        return (), f"kintree_table lists joint(s) {late} before their parents"
    return parents, None


def _validate(raw: Mapping[str, Any], path: Path, num_betas: int) -> SMPLModelData:
    """Check every array of a model file; report every problem at once."""
    missing = [k for k in REQUIRED_KEYS if k not in raw]
    if missing:
        raise ModelFileError(path, f"missing key(s) {', '.join(missing)} (an SMPL model file holds {', '.join(REQUIRED_KEYS)})")
    arrays: dict[str, np.ndarray] = {}
    problems: list[str] = []
    for key in REQUIRED_KEYS:
        try:
            arrays[key] = _to_array(raw[key])
        except ValueError as exc:
            problems.append(f"{key} {exc}")
    if problems:
        raise ModelFileError(path, "; ".join(problems))

    v_template, kintree = arrays["v_template"], arrays["kintree_table"]
    if v_template.ndim != 2 or v_template.shape[1] != 3:
        problems.append(f"v_template has shape {v_template.shape}, expected (V, 3)")
    if kintree.ndim != 2 or kintree.shape[0] != 2:
        problems.append(f"kintree_table has shape {kintree.shape}, expected (2, J)")
    if problems:
        raise ModelFileError(path, "; ".join(problems))
    n_verts, n_joints = v_template.shape[0], kintree.shape[1]
    if n_joints != len(SMPL_JOINT_NAMES):
        problems.append(f"kintree_table has {n_joints} joints; an SMPL body has {len(SMPL_JOINT_NAMES)}")
    parents, kintree_problem = _parents_from_kintree(kintree)
    if kintree_problem:
        problems.append(kintree_problem)

    expected = {
        "shapedirs": ((n_verts, 3, None), f"({n_verts}, 3, K >= {num_betas})"),
        "posedirs": ((n_verts, 3, (n_joints - 1) * 9), f"({n_verts}, 3, {(n_joints - 1) * 9})"),
        "J_regressor": ((n_joints, n_verts), f"({n_joints}, {n_verts})"),
        "weights": ((n_verts, n_joints), f"({n_verts}, {n_joints})"),
        "f": ((None, 3), "(F, 3)"),
    }
    for key, (shape, text) in expected.items():
        actual = arrays[key].shape
        if len(actual) != len(shape) or any(s is not None and a != s for a, s in zip(actual, shape)):
            problems.append(f"{key} has shape {actual}, expected {text}")
    if arrays["shapedirs"].ndim == 3 and arrays["shapedirs"].shape[2] < num_betas:
        problems.append(f"shapedirs has {arrays['shapedirs'].shape[2]} shape directions, fewer than the {num_betas} betas used")
    for key in ("v_template", "shapedirs", "posedirs", "J_regressor", "weights"):
        if not np.all(np.isfinite(arrays[key])):
            problems.append(f"{key} holds non-finite values")
    faces = arrays["f"]
    if not np.issubdtype(faces.dtype, np.integer):
        problems.append(f"f holds {faces.dtype} values, expected vertex indices (integers)")
    elif faces.size and (faces.min() < 0 or faces.max() >= n_verts):
        problems.append(f"f refers to vertices outside 0..{n_verts - 1}")
    weights = arrays["weights"]
    if weights.shape == (n_verts, n_joints) and np.all(np.isfinite(weights)):
        off = np.abs(weights.sum(1) - 1.0)
        if off.max() > 1e-3:
            problems.append(f"weights rows must sum to 1 (vertex {int(off.argmax())} sums to {weights[off.argmax()].sum():.4f})")
    if problems:
        raise ModelFileError(path, "; ".join(problems))
    # C order whatever the file's: the same model gives bit-identical results from every form.
    def as_f64(a: np.ndarray) -> np.ndarray:
        return np.ascontiguousarray(a, dtype=np.float64)

    return SMPLModelData(
        v_template=as_f64(v_template),
        shapedirs=as_f64(arrays["shapedirs"][:, :, :num_betas]),
        posedirs=as_f64(arrays["posedirs"]),
        j_regressor=as_f64(arrays["J_regressor"]),
        weights=as_f64(weights),
        parents=parents,
        faces=np.ascontiguousarray(faces, dtype=np.int64),
    )


def read_smpl_model(path: str | Path, num_betas: int = NUM_BETAS) -> SMPLModelData:
    """Read and validate an SMPL-format model (``.pkl``, chumpy or plain, or ``.npz``).

    Raises:
        ModelFileError: the file is missing, not a model file, or its arrays are malformed.
    """
    path = Path(path)
    if not path.is_file():
        raise ModelFileError(path, "does not exist" if not path.exists() else "is not a file")
    suffix = path.suffix.lower()
    if suffix not in MODEL_SUFFIXES:
        raise ModelFileError(path, f"has suffix {path.suffix or '(none)'!r}; an SMPL model file is .pkl or .npz")
    raw = _read_pickle(path) if suffix == ".pkl" else _read_npz(path)
    return _validate(raw, path, num_betas)


def read_kid_template(path: str | Path, n_vertices: int) -> np.ndarray:
    """(V, 3) float64 kid template from an ``.npy`` file (AGORA's ``smpl_kid_template.npy``).

    Raises:
        ModelFileError: the file is missing, not a plain ``.npy`` array, or not (n_vertices, 3).
    """
    path = Path(path)
    if not path.is_file():
        raise ModelFileError(path, "does not exist" if not path.exists() else "is not a file")
    if path.suffix.lower() != ".npy":
        raise ModelFileError(path, f"has suffix {path.suffix or '(none)'!r}; the kid template is an .npy array")
    try:
        template = np.load(path, allow_pickle=False)
    except Exception as exc:  # noqa: BLE001 - np.load reports bad files through many types
        raise ModelFileError(path, f"is not a readable .npy array ({type(exc).__name__}: {exc})") from exc
    if not isinstance(template, np.ndarray) or not np.issubdtype(template.dtype, np.number):
        raise ModelFileError(path, "does not hold a numeric array")
    if template.shape != (n_vertices, 3):
        raise ModelFileError(path, f"has shape {template.shape}; the model's mesh needs ({n_vertices}, 3)")
    if not np.all(np.isfinite(template)):
        raise ModelFileError(path, "holds non-finite values")
    return template.astype(np.float64)


def kid_shape_direction(kid_template: np.ndarray, v_template: np.ndarray) -> np.ndarray:
    """(V, 3) AGORA's kid shape direction: the mean-centred kid template minus the adult template.

    See the module docstring for the formula and its sources.
    """
    return (kid_template - kid_template.mean(axis=0, keepdims=True)) - v_template


# ---------------------------------------------------------------------------------------------
# The body model


class SMPLABody:
    """Batched, differentiable SMPL-A forward on CPU or CUDA in float32 or float64.

    Shape is ten betas then alpha (``shape_labels``); ``body_pose`` rotates SMPL's 23 non-root
    joints; ``global_orient`` rotates the body about its pelvis joint and ``transl`` is added
    after, as in SMPL. Coordinates are SMPL's (metres, y up, facing +z) before the global
    transform.

    Args:
        model_path: SMPL-format ``.pkl`` or ``.npz``.
        kid_template_path: ``.npy`` kid template with the model's vertex count.
        device: torch device string.
        dtype: ``torch.float32`` or ``torch.float64``.
        keypoint_vertex_ids: vertex of each face and foot keypoint (the 11 names of
            :data:`SMPL_KEYPOINT_VERTEX_IDS`); defaults to SMPL's standard ids, and must be given
            for meshes that are not SMPL's 6,890 vertices.
    Raises:
        ModelFileError: a file is missing or malformed.
        ConfigError: ``keypoint_vertex_ids`` is incomplete or out of range.
    """

    name = "smpl-a"
    shape_labels: tuple[str, ...] = tuple(f"beta{i}" for i in range(NUM_BETAS)) + ("alpha",)
    pose_bones: tuple[str, ...] = SMPL_JOINT_NAMES[1:]
    keypoint_names: tuple[str, ...] = KEYPOINT_NAMES

    def __init__(
        self,
        model_path: str | Path,
        kid_template_path: str | Path,
        *,
        device: str = "cpu",
        dtype: torch.dtype = torch.float32,
        keypoint_vertex_ids: Mapping[str, int] | None = None,
    ):
        data = read_smpl_model(model_path, NUM_BETAS)
        n_verts = data.v_template.shape[0]
        kid = read_kid_template(kid_template_path, n_verts)
        vertex_ids = self._vertex_ids(keypoint_vertex_ids, n_verts, Path(model_path))
        self.device = torch.device(device)
        self.dtype = dtype
        self.parents = data.parents
        self.faces = torch.from_numpy(data.faces)  # (F, 3)

        shapedirs = np.concatenate([data.shapedirs, kid_shape_direction(kid, data.v_template)[..., None]], axis=2)
        # Joints are linear in the shaped mesh, so the regressor is applied to the template and
        # to each shape direction once here: the same joints, without regressing V vertices per call.
        joint_template = data.j_regressor @ data.v_template  # (J, 3)
        joint_shapedirs = np.einsum("jv,vdk->jdk", data.j_regressor, shapedirs)  # (J, 3, K + 1)

        def tensor(array: np.ndarray) -> torch.Tensor:
            return torch.as_tensor(array, dtype=dtype, device=self.device)

        self._v_template = tensor(data.v_template)[None]  # (1, V, 3)
        self._shapedirs = tensor(shapedirs)  # (V, 3, 11)
        self._posedirs = tensor(data.posedirs)  # (V, 3, 207)
        self._weights = tensor(data.weights)  # (V, 24)
        self._j_regressor = tensor(data.j_regressor)  # (24, V)
        self._joint_template = tensor(joint_template)[None]  # (1, 24, 3)
        self._joint_shapedirs = tensor(joint_shapedirs)  # (24, 3, 11)

        # Fast path: only the vertices that are keypoints are shaped and skinned.
        subset = np.array(sorted(set(vertex_ids.values())), dtype=np.int64)
        self._subset = torch.as_tensor(subset, device=self.device)
        self._subset_template = self._v_template[:, self._subset]
        self._subset_shapedirs = self._shapedirs[self._subset]
        self._subset_posedirs = self._posedirs[self._subset]
        self._subset_weights = self._weights[self._subset]
        n_joints = len(self.parents)
        fast, full = [], []
        for kp in KEYPOINT_NAMES:
            if kp in KEYPOINT_JOINTS:
                fast.append(KEYPOINT_JOINTS[kp])
                full.append(KEYPOINT_JOINTS[kp])
            else:
                fast.append(n_joints + int(np.searchsorted(subset, vertex_ids[kp])))
                full.append(n_joints + vertex_ids[kp])
        self._kp_index_fast = torch.tensor(fast, device=self.device)
        self._kp_index_full = torch.tensor(full, device=self.device)
        self.keypoint_vertex_ids = dict(vertex_ids)
        logger.info(
            "SMPL-A model from %s and %s: %d vertices, %d joints, %d betas + alpha",
            Path(model_path).name, Path(kid_template_path).name, n_verts, n_joints, NUM_BETAS,
        )

    @staticmethod
    def _vertex_ids(given: Mapping[str, int] | None, n_verts: int, model_path: Path) -> dict[str, int]:
        if given is None:
            if n_verts != SMPL_VERTEX_COUNT:
                raise ModelFileError(
                    model_path,
                    f"has {n_verts} vertices, not SMPL's {SMPL_VERTEX_COUNT}: pass keypoint_vertex_ids for its face and foot keypoints",
                )
            return dict(SMPL_KEYPOINT_VERTEX_IDS)
        missing = sorted(set(SMPL_KEYPOINT_VERTEX_IDS) - set(given))
        unknown = sorted(set(given) - set(SMPL_KEYPOINT_VERTEX_IDS))
        outside = sorted(k for k, v in given.items() if k in SMPL_KEYPOINT_VERTEX_IDS and not 0 <= int(v) < n_verts)
        problems = []
        if missing:
            problems.append(f"missing {', '.join(missing)}")
        if unknown:
            problems.append(f"unknown {', '.join(unknown)}")
        if outside:
            problems.append(f"outside 0..{n_verts - 1}: {', '.join(outside)}")
        if problems:
            raise ConfigError("keypoint_vertex_ids: " + "; ".join(problems))
        return {k: int(v) for k, v in given.items()}

    @property
    def n_vertices(self) -> int:
        return int(self._v_template.shape[1])

    def initial_shape(self, alpha: float = 1.0) -> torch.Tensor:
        """(1, 11) zero betas and ``alpha`` (1: the kid template, where AionHMR starts)."""
        shape = torch.zeros(1, len(self.shape_labels), dtype=self.dtype, device=self.device)
        shape[0, -1] = alpha
        return shape

    def rest_vertices(self, shape: torch.Tensor) -> torch.Tensor:
        """(P, V, 3) shaped rest mesh (T-pose) of (P, 11) shapes, metres."""
        return self._v_template + blend_shapes(shape, self._shapedirs)

    def rest_joints(self, shape: torch.Tensor) -> torch.Tensor:
        """(P, 24, 3) rest joints of (P, 11) shapes: the regressor applied to the shaped mesh."""
        return self._joint_template + blend_shapes(shape, self._joint_shapedirs)

    def pose(
        self,
        shape: torch.Tensor,
        global_orient: torch.Tensor,
        transl: torch.Tensor,
        body_pose: torch.Tensor,
        *,
        vertices: bool = False,
    ) -> BodyOutput:
        """Pose the body.

        Args:
            shape: (1 or B, 11) betas then alpha.
            global_orient: (B, 3) axis-angle about the pelvis joint.
            transl: (B, 3) metres.
            body_pose: (B, 23, 3) axis-angle per joint, in its parent's frame.
            vertices: also shape, skin and return the whole mesh.
        Returns:
            :class:`BodyOutput` with ``keypoints`` (B, 23, 3), ``joints`` (B, 24, 3) and, with
            ``vertices``, ``vertices`` (B, V, 3), metres.
        """
        if shape.shape[-1] != len(self.shape_labels) or tuple(body_pose.shape[1:]) != (len(self.pose_bones), 3):
            raise ValueError(
                f"SMPL-A takes shape (P, {len(self.shape_labels)}) and body_pose (B, {len(self.pose_bones)}, 3), "
                f"got {tuple(shape.shape)} and {tuple(body_pose.shape)}"
            )
        rotmats = batch_rodrigues(torch.cat([global_orient[:, None], body_pose], dim=1))  # (B, 24, 3, 3)
        rest_joints = self.rest_joints(shape)
        if vertices:
            points, joints = articulate(
                self.rest_vertices(shape), rest_joints, rotmats, self.parents, self._weights, self._posedirs
            )
            index = self._kp_index_full
        else:
            rest_points = self._subset_template + blend_shapes(shape, self._subset_shapedirs)
            points, joints = articulate(
                rest_points, rest_joints, rotmats, self.parents, self._subset_weights, self._subset_posedirs
            )
            index = self._kp_index_fast
        offset = transl[:, None]
        joints = joints + offset
        points = points + offset
        keypoints = torch.cat([joints, points], dim=1)[:, index]
        return BodyOutput(keypoints=keypoints, joints=joints, vertices=points if vertices else None)

    def height(self, shape: torch.Tensor) -> torch.Tensor:
        """(P,) rest-pose standing height in metres: the shaped T-pose mesh's extent along y."""
        y = self.rest_vertices(shape)[..., 1]
        return y.max(1).values - y.min(1).values

    def camera_facing_orient(self, batch: int) -> torch.Tensor:
        """(B, 3) global orientation that stands the body upright facing a camera."""
        return torch.tensor(_CAMERA_FACING_ROTVEC, dtype=self.dtype, device=self.device).expand(batch, 3).clone()

    def vertex_regions(self) -> np.ndarray:
        """(V,) body region of each vertex by its heaviest joint, in the regions anny's
        :func:`~anonymizer.body.anny_model.bone_region` names (SMPL has no separate eyes)."""
        heaviest = self._weights.argmax(1).cpu().numpy()
        names = np.array([_SMPL_JOINT_REGIONS.get(n, "trunk") for n in SMPL_JOINT_NAMES])
        return names[heaviest]

    def regress_joints(self, vertices: torch.Tensor) -> torch.Tensor:
        """(B, 24, 3) SMPL joints of (B, V, 3) meshes (e.g. ground-truth meshes in evaluation)."""
        return regress_joints(self._j_regressor, vertices)
