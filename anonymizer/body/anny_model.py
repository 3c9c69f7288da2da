"""The embedded default body model: anny (Apache-2.0 code, CC0 assets, infants to elders).

:class:`AnnyBody` wraps one ``anny.Anny`` model and exposes what fitting and rendering need:
phenotype and per-bone rotations in; vertices, 23 keypoints (COCO-17 + 6 foot points, from
anny's own COCO regressor) and standing height out. Coordinates are anny's (metres, z up) before
the global rigid transform; after it, whatever frame ``global_orient``/``transl`` map into (the
fit uses the camera frame).

The fast path skins only the vertices the keypoint regressor reads, which is what the fit's loss
needs; the full mesh is skinned only for rendering and packaging.
"""

from __future__ import annotations

import functools
import logging
import time
import warnings

import numpy as np
import torch

from anonymizer.body.interface import KEYPOINT_NAMES, BodyOutput
from anonymizer.body.kernels import dense_lbs, regressed_lbs, rigid_homogeneous, rotvec_to_rotmat
from anonymizer.core.errors import ModelFileError

logger = logging.getLogger(__name__)

PHENOTYPE_LABELS: tuple[str, ...] = ("gender", "age", "muscle", "weight", "height", "proportions")

# Bones the fit poses, chosen so every keypoint of KEYPOINT_NAMES is reachable: the main joints of
# legs, arms, spine, neck and head. Twist and finger bones keep their rest rotation.
POSE_BONES: tuple[str, ...] = (
    "upperleg01.L", "lowerleg01.L", "foot.L",
    "upperleg01.R", "lowerleg01.R", "foot.R",
    "spine04", "spine02",
    "clavicle.L", "upperarm01.L", "lowerarm01.L",
    "clavicle.R", "upperarm01.R", "lowerarm01.R",
    "neck01", "head",
)  # fmt: skip

# anny's mapping from its age parameter to years (anny/data/shape_calibration, the
# "morphological_age_mapping" shared by boys.pth and girls.pth).
AGE_PARAM_ANCHORS = (0.0, 0.05, 0.215, 0.415, 0.67, 0.77, 0.83, 1.0)
AGE_YEARS_ANCHORS = (0.0, 1.0, 4.0, 11.0, 16.0, 18.0, 64.0, 110.0)

# Rotation from anny's body frame (z up, facing -y) to a camera frame (y down, z forward) in
# which the body stands upright and faces the camera.
ANNY_TO_CAMERA_FACING = torch.tensor(
    [[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]], dtype=torch.float64
)


def _interp(x: torch.Tensor, xs: tuple[float, ...], ys: tuple[float, ...]) -> torch.Tensor:
    """Piecewise-linear map through the anchors, extrapolated at both ends."""
    xs_t = torch.tensor(xs, dtype=x.dtype, device=x.device)
    ys_t = torch.tensor(ys, dtype=x.dtype, device=x.device)
    idx = torch.clamp(torch.searchsorted(xs_t, x.detach().contiguous()) - 1, 0, len(xs) - 2)
    x0, x1, y0, y1 = xs_t[idx], xs_t[idx + 1], ys_t[idx], ys_t[idx + 1]
    return y0 + (x - x0) * (y1 - y0) / (x1 - x0)


def age_param_to_years(age: torch.Tensor) -> torch.Tensor:
    return _interp(age, AGE_PARAM_ANCHORS, AGE_YEARS_ANCHORS)


def years_to_age_param(years: torch.Tensor) -> torch.Tensor:
    return _interp(years, AGE_YEARS_ANCHORS, AGE_PARAM_ANCHORS)


def bone_region(label: str) -> str:
    """Body region of an anny bone: head, eyes, upper_arms, hands (forearms to fingertips),
    feet, or trunk (root, pelvis, spine and legs)."""
    base = label.split(".")[0].rstrip("0123456789-")
    if base == "eye":
        return "eyes"
    if base in ("head", "neck"):
        return "head"
    if base in ("lowerarm", "wrist", "finger", "metacarpal"):
        return "hands"
    if base in ("clavicle", "shoulder", "upperarm"):
        return "upper_arms"
    if base in ("foot", "toe"):
        return "feet"
    return "trunk"


@functools.lru_cache(maxsize=4)
def _build_anny(device: str, dtype: torch.dtype = torch.float64):
    """One anny model per process, device and dtype.

    anny builds in float64; a float32 copy halves the work of the rest model and kinematic
    chain, which dominate a fit once skinning is reduced to the keypoints.
    """
    if dtype != torch.float64:
        model, regressor = _build_anny(device, torch.float64)
        import copy

        model32 = copy.deepcopy(model).to(dtype)
        return model32, regressor
    try:
        import anny
    except ImportError as exc:  # pragma: no cover - anny is a hard dependency
        raise ModelFileError("anny", f"the anny package cannot be imported ({exc})") from exc
    started = time.perf_counter()
    from anny.paths import get_anny_cache_path

    cache = get_anny_cache_path()
    # Only an empty cache means a real build; every later process loads in about a second and
    # says nothing (a notice per worker per run read as if each rebuilt the model).
    building = not cache.is_dir() or not any(cache.iterdir())
    logger.log(
        logging.INFO if building else logging.DEBUG,
        "building the anny body model (the first time on a machine takes about a minute and "
        "writes ~800 MB to anny's cache, $ANNY_CACHE_DIR; later builds take a second)" if building else "loading the anny body model from its cache",
    )
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        model = anny.Anny(skinning_method="lbs").to(device)
        regressor = anny.KeypointsRegressor.coco(model)
    seconds = time.perf_counter() - started
    logger.log(logging.INFO if building else logging.DEBUG, "anny body model ready in %.1f s", seconds)
    return model, regressor


class AnnyBody:
    """Batched, differentiable anny forward on CPU or CUDA in float32 or float64.

    Implements :class:`anonymizer.body.interface.BodyModel` (``pose``, ``height``,
    ``initial_shape``, ``camera_facing_orient``); :meth:`pose` is the one way to pose it.

    Args:
        device: torch device string, ``"cpu"`` or ``"cuda"``.
        dtype: ``torch.float32`` (fast) or ``torch.float64`` (gradient checks).
        regressor_mass: keep, per keypoint, the largest regressor weights that add up to this
            fraction (renormalised); 1.0 keeps every vertex.
    """

    name = "anny"
    shape_labels: tuple[str, ...] = PHENOTYPE_LABELS
    keypoint_names: tuple[str, ...] = KEYPOINT_NAMES

    def __init__(self, device: str = "cpu", dtype: torch.dtype = torch.float32, regressor_mass: float = 0.995):
        model, regressor = _build_anny(device, dtype)
        self.device = torch.device(device)
        self.dtype = dtype
        self._model = model
        self.bone_labels: list[str] = list(model.bone_labels)
        self.faces = model.get_triangular_faces().cpu()  # (F, 3)
        self.pose_bones = POSE_BONES
        self._pose_index = torch.tensor([self.bone_labels.index(b) for b in POSE_BONES], device=self.device)
        weights = regressor.regression_weights.to(device=self.device, dtype=torch.float64)  # (K, V)
        self.keypoint_labels = list(regressor.labels)
        kept = torch.zeros_like(weights, dtype=torch.bool)
        for k in range(weights.shape[0]):
            order = torch.argsort(weights[k], descending=True)
            cumulative = torch.cumsum(weights[k, order], 0)
            n_keep = int(torch.searchsorted(cumulative, torch.tensor(regressor_mass * float(cumulative[-1]), dtype=cumulative.dtype, device=cumulative.device))) + 1
            kept[k, order[:n_keep]] = True
        subset = torch.nonzero(kept.any(0)).squeeze(1)  # (S,)
        pruned = torch.where(kept, weights, torch.zeros_like(weights))[:, subset]
        self._subset = subset
        self._regressor_sparse = (pruned / pruned.sum(1, keepdim=True)).to(dtype)  # (K, S)
        self._regressor_dense = weights.to(dtype)  # (K, V)
        # Dense (vertices, bones) skinning weights: one matrix product beats gathering 9 bone
        # transforms per vertex by ~5x on CPU.
        dense = torch.zeros(len(model.template_vertices), len(self.bone_labels), dtype=torch.float64, device=self.device)
        dense.scatter_add_(1, model.vertex_bone_indices.long(), model.vertex_bone_weights.to(torch.float64))
        self._all_weights = dense.to(dtype)  # (V, J)
        self._subset_weights = dense[subset].to(dtype)  # (S, J)
        self._orient_to_camera = ANNY_TO_CAMERA_FACING.to(device=self.device, dtype=dtype)
        self._rest_cache: tuple[torch.Tensor, dict[str, torch.Tensor]] | None = None
        self._grad_rest: tuple[torch.Tensor, int, dict[str, torch.Tensor]] | None = None

    @property
    def n_regressor_vertices(self) -> int:
        return int(self._subset.numel())

    def _coefficients(self, phenotype: torch.Tensor) -> torch.Tensor:
        """anny's blendshape coefficients of (P, 6) phenotypes, float64, no local changes."""
        model = self._model
        pheno64 = phenotype.to(dtype=model.dtype)
        return model._get_phenotype_blendshape_coefficients(
            pheno64,
            torch.zeros((pheno64.shape[0], len(model.local_change_labels)), dtype=model.dtype, device=self.device),
            torch.zeros((pheno64.shape[0], len(model.facial_action_labels)), dtype=model.dtype, device=self.device),
        )

    def _rest(self, phenotype: torch.Tensor) -> dict[str, torch.Tensor]:
        """Rest model for (P, 6) phenotypes, computed by anny in float64 then cast.

        The rest model of the last phenotype that needed no gradient is kept: a fit poses one
        fixed shape hundreds of times (its first stage, its restarts), and building the rest
        model is most of a forward pass.
        """
        cached = None if phenotype.requires_grad else self._cached_rest(phenotype)
        if cached is not None:
            return cached
        full = self._model.get_rest_model(self._coefficients(phenotype))
        rest = {"rest_vertices": full["rest_vertices"], "rest_bone_poses": full["rest_bone_poses"]}
        if phenotype.requires_grad:
            # The very tensor a loss also asks the height of: its graph is shared, not rebuilt.
            self._grad_rest = (phenotype, phenotype._version, rest)
        else:
            self._rest_cache = (phenotype.detach().clone(), rest)
        return rest

    def _cached_rest(self, phenotype: torch.Tensor) -> dict[str, torch.Tensor] | None:
        """The kept rest model of ``phenotype``: by value for a fixed one; for one with a gradient,
        only the very tensor the last forward pass built it from, and only once (:meth:`height`
        right after the forward of the same loss)."""
        if phenotype.requires_grad:
            kept, self._grad_rest = self._grad_rest, None
            if kept is not None and kept[0] is phenotype and kept[1] == phenotype._version:
                return kept[2]
            return None
        if self._rest_cache is not None:
            key, rest = self._rest_cache
            if key.shape == phenotype.shape and key.dtype == phenotype.dtype and torch.equal(key, phenotype):
                return rest
        return None

    def _delta_transforms(
        self, global_orient: torch.Tensor, transl: torch.Tensor, body_pose: torch.Tensor
    ) -> torch.Tensor:
        """(B, J, 4, 4) per-bone deltas: rigid root, rotations for POSE_BONES, identity elsewhere."""
        batch = body_pose.shape[0]
        dtype = self._model.dtype
        deltas = torch.eye(4, dtype=dtype, device=self.device).repeat(batch, len(self.bone_labels), 1, 1)
        rot = rotvec_to_rotmat(body_pose.to(dtype))  # (B, NB, 3, 3)
        deltas = deltas.index_put((torch.arange(batch, device=self.device)[:, None], self._pose_index[None]), rigid_homogeneous(rot))
        root = rigid_homogeneous(rotvec_to_rotmat(global_orient.to(dtype)), transl.to(dtype))
        return torch.cat([root[:, None], deltas[:, 1:]], dim=1)

    def _evaluate(
        self,
        phenotype: torch.Tensor,
        global_orient: torch.Tensor,
        transl: torch.Tensor,
        body_pose: torch.Tensor,
        vertices: bool,
    ) -> BodyOutput:
        model = self._model
        rest = self._rest(phenotype)
        deltas = self._delta_transforms(global_orient, transl, body_pose)
        bone_transforms, bone_poses = model.get_bone_transforms(deltas, rest["rest_bone_poses"].expand(deltas.shape[0], -1, -1, -1))
        bone_transforms = bone_transforms.to(self.dtype)
        joints = bone_poses[..., :3, 3].to(self.dtype)  # (B, J, 3) bone heads
        rest_vertices = rest["rest_vertices"].to(self.dtype)
        if vertices:
            verts = dense_lbs(rest_vertices, self._all_weights, bone_transforms)
            keypoints = torch.einsum("kv,bvd->bkd", self._regressor_dense, verts)
            return BodyOutput(keypoints=keypoints, joints=joints, vertices=verts)
        keypoints = regressed_lbs(rest_vertices[:, self._subset], self._subset_weights, self._regressor_sparse, bone_transforms)
        return BodyOutput(keypoints=keypoints, joints=joints, vertices=None)

    def pose_subjects(
        self,
        shapes: torch.Tensor,
        subject: torch.Tensor,
        global_orient: torch.Tensor,
        transl: torch.Tensor,
        body_pose: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Keypoints of many frames of a few subjects, each subject's rest model built once.

        :meth:`pose` builds the rest model of every row's phenotype, which dominates its cost;
        generating training data poses each subject in several frames.

        Args:
            shapes: (P, 6) phenotypes.
            subject: (B,) int64 index into ``shapes`` of each frame.
            global_orient, transl, body_pose: as :meth:`pose`, (B, ...).
        Returns:
            ((B, 23, 3) keypoints in metres, (P,) standing heights in metres).
        """
        rest = self._rest(shapes)
        z = rest["rest_vertices"][..., 2]
        heights = (z.max(1).values - z.min(1).values).to(self.dtype)
        deltas = self._delta_transforms(global_orient, transl, body_pose)
        bone_transforms, _ = self._model.get_bone_transforms(deltas, rest["rest_bone_poses"][subject])
        points = rest["rest_vertices"][:, self._subset][subject].to(self.dtype)
        keypoints = regressed_lbs(points, self._subset_weights, self._regressor_sparse, bone_transforms.to(self.dtype))
        return keypoints, heights

    def pose(
        self,
        shape: torch.Tensor,
        global_orient: torch.Tensor,
        transl: torch.Tensor,
        body_pose: torch.Tensor,
        *,
        vertices: bool = False,
    ) -> BodyOutput:
        """Pose the body (:meth:`~anonymizer.body.interface.BodyModel.pose`).

        Args:
            shape: (1 or B, 6) phenotype in PHENOTYPE_LABELS order, each in [0, 1].
            global_orient: (B, 3) axis-angle of the whole body about the origin.
            transl: (B, 3) metres.
            body_pose: (B, len(POSE_BONES), 3) axis-angle per posed bone (anny's local-ref frame).
            vertices: also skin and return the full mesh.
        Returns:
            ``keypoints`` (B, 23, 3), ``joints`` (B, J, 3) the heads of anny's J bones and, with
            ``vertices``, ``vertices`` (B, V, 3), metres.
        """
        return self._evaluate(shape, global_orient, transl, body_pose, vertices)

    def height(self, phenotype: torch.Tensor) -> torch.Tensor:
        """(P,) rest-pose standing height in metres (top of head to sole, along anny's z)."""
        cached = self._cached_rest(phenotype)
        # The rest vertices alone: the bones' rest orientations (a Procrustes per bone) are not needed.
        vertices = cached["rest_vertices"] if cached is not None else self._model.get_rest_vertices(self._coefficients(phenotype))
        z = vertices[..., 2]
        return (z.max(1).values - z.min(1).values).to(self.dtype)

    def initial_shape(self, age_years: float = 6.0) -> torch.Tensor:
        """(1, 6) phenotype a fit starts from: every label at 0.5, the age of ``age_years`` (a child)."""
        shape = torch.full((1, len(PHENOTYPE_LABELS)), 0.5, dtype=self.dtype, device=self.device)
        shape[0, PHENOTYPE_LABELS.index("age")] = float(years_to_age_param(torch.tensor(float(age_years), dtype=torch.float64)))
        return shape

    def vertex_regions(self) -> np.ndarray:
        """(V,) body region (see :func:`bone_region`) of each vertex, by its heaviest bone."""
        model = self._model
        heaviest = model.vertex_bone_indices[torch.arange(len(model.vertex_bone_indices)), model.vertex_bone_weights.argmax(1)]
        return np.array([bone_region(self.bone_labels[int(b)]) for b in heaviest.cpu()])

    def camera_facing_orient(self, batch: int) -> torch.Tensor:
        """(B, 3) global orientation that stands the body upright facing a camera."""
        from anonymizer.body.kernels import rotmat_to_rotvec

        return rotmat_to_rotvec(self._orient_to_camera)[None].expand(batch, 3).clone()
