"""A subject's skeleton rig: joints, bind and reference poses, skin weights, and posing kernels.

Skeleton formats (UsdSkel, BVH, glTF) need what a point cache does not: the joint hierarchy, the
bind pose the mesh was skinned in, a rest pose for joints that are not animated, and per-frame
local joint transforms. :class:`SkeletonRig` takes these once per subject from the body model
and turns stored body parameters into joint transforms with pure numpy kernels, so writers
never call the body model per frame.

The posing rule is anny's ``local-ref`` forward kinematics (``anny.utils.kinematics``): with
``Q_c = [U_c | q_c]`` the reference pose (every delta the identity), a bone ``c`` of parent
``p`` posed by rotation ``D_c`` has the local transform

    L_c(D_c) = (Q_p^-1 Q_c) [U_c^T D_c U_c | 0]

which is constant for bones the fit does not pose, and the root's world pose is
``[R(global_orient) | transl]``. Tests compare every kernel with anny's own forward pass.

SMPL-A (:meth:`SkeletonRig.from_smpl`) fits the same rule with ``U_c = I`` and
``Q_c = [I | j_c]`` (the shaped rest joints): ``L_c = [D_c | j_c - j_p]``; its root turns about
the pelvis, so the root's world pose is ``[R(global_orient) | transl + j_0]`` (``root_offset``).
SMPL's pose correctives are linear in the pose feature ``f = vec(R_c - I)`` of its 23 joints
(207 numbers) and act on the rest mesh before skinning, which is what UsdSkel blend shapes and
glTF morph targets do: the rig carries them as ``blend_shapes`` (B, V, 3) with per-frame weights
``w = basis @ f`` (:meth:`SkeletonRig.blend_weights`). With all 207 (``basis = I``) the export
is SMPL-A exactly; with fewer, ``blend_shapes`` are the leading principal directions of
``posedirs`` (an SVD), which trades file size for a stated vertex error.

A rig may hold no mesh (:meth:`SkeletonRig.without_mesh`): SMPL's licence forbids
redistributing the model, and a shaped SMPL mesh, its skin weights or its correctives are
derived from it, so by default SMPL-A exports carry the skeleton and animation only.

Frames: joint transforms and vertices are in the fit's frame (metres, OpenCV camera axes: x
right, y down, z forward); the bind pose is in the body model's frame (metres; anny z up, SMPL
y up). Writers that need a Y-up frame rotate the whole skeleton by :data:`CV_TO_Y_UP` at its root.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Sequence

import numpy as np
from scipy.spatial.transform import Rotation

from anonymizer.core.errors import StageError

# OpenCV camera axes -> Y-up axes (x right, y up, z backward): 180 degrees about x.
CV_TO_Y_UP = np.diag([1.0, -1.0, -1.0, 1.0])
# Body frames -> Y-up axes (how a skeleton format shows the rest pose).
ANNY_TO_Y_UP = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])  # anny: z up
SMPL_POSE_FEATURES = 207  # 23 joints x 9: SMPL's pose-corrective feature


def rotvec_to_matrix(rotvec: np.ndarray) -> np.ndarray:
    """(..., 3) axis-angle in radians -> (..., 3, 3) rotation matrices (float64)."""
    rotvec = np.asarray(rotvec, dtype=np.float64)
    flat = Rotation.from_rotvec(rotvec.reshape(-1, 3)).as_matrix()
    return flat.reshape(rotvec.shape[:-1] + (3, 3))


def matrix_to_quat_xyzw(rotation: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotations -> (..., 4) unit quaternions (x, y, z, w), w >= 0."""
    rotation = np.asarray(rotation, dtype=np.float64)
    quat = Rotation.from_matrix(rotation.reshape(-1, 3, 3)).as_quat(canonical=True)
    return quat.reshape(rotation.shape[:-2] + (4,))


def rigid(rotation: np.ndarray, translation: np.ndarray | None = None) -> np.ndarray:
    """(..., 3, 3) rotations and (..., 3) translations -> (..., 4, 4) homogeneous transforms."""
    out = np.zeros(rotation.shape[:-2] + (4, 4))
    out[..., :3, :3] = rotation
    if translation is not None:
        out[..., :3, 3] = translation
    out[..., 3, 3] = 1.0
    return out


def rigid_inverse(transform: np.ndarray) -> np.ndarray:
    """Inverse of (..., 4, 4) rigid transforms, by transposing the rotation."""
    rot_t = np.swapaxes(transform[..., :3, :3], -1, -2)
    return rigid(rot_t, -np.einsum("...ij,...j->...i", rot_t, transform[..., :3, 3]))


@dataclass(frozen=True, eq=False)
class SkeletonRig:
    """Everything skeleton formats need about one subject, fixed over a session.

    Attributes (J joints, V vertices, K influences per vertex, A animated joints):
        joint_names: (J,) body-model bone names, parents before children.
        parents: (J,) int, parent joint index, -1 for the root (joint 0).
        bind_world: (J, 4, 4) bind pose of each joint, body frame, metres.
        reference_local: (J, 4, 4) local transform of each joint at identity deltas (its
            parent's reference frame; the root's is its world pose).
        reference_rotation: (J, 3, 3) ``U_c``, the reference orientation of each joint.
        animated: (A,) joint indices the parameters move: the root, then ``pose_bones`` order.
        rest_vertices: (V, 3) the mesh in the bind pose, body frame, metres; None without a mesh.
        faces: (F, 3) int vertex indices (None without a mesh).
        skin_weights: (V, K) float, rows sum to 1 (None without a mesh).
        skin_joints: (V, K) int joint index of each weight (None without a mesh).
        body_model: the body model's name (``anny``, ``smpl-a``).
        body_to_y_up: (3, 3) rotation of the body frame to Y-up axes.
        root_offset: (3,) metres added to ``transl`` for the root's world position.
        blend_shapes: (B, V, 3) rest-pose offsets applied before skinning, metres, or None.
        blend_basis: (B, P) per-frame blend-shape weights are ``blend_basis @ feature``.
        corrective_bones: (P / 9,) columns of ``body_pose`` whose ``R - I`` form the feature.
    """

    joint_names: tuple[str, ...]
    parents: np.ndarray
    bind_world: np.ndarray
    reference_local: np.ndarray
    reference_rotation: np.ndarray
    animated: np.ndarray
    rest_vertices: np.ndarray | None
    faces: np.ndarray | None
    skin_weights: np.ndarray | None
    skin_joints: np.ndarray | None
    body_model: str = "anny"
    body_to_y_up: np.ndarray = field(default_factory=lambda: ANNY_TO_Y_UP.copy())
    root_offset: np.ndarray = field(default_factory=lambda: np.zeros(3))
    blend_shapes: np.ndarray | None = None
    blend_basis: np.ndarray | None = None
    corrective_bones: np.ndarray | None = None

    @classmethod
    def from_anny(cls, body, phenotype: dict[str, float], pose_bones: Sequence[str]) -> SkeletonRig:
        """The rig of one anny subject (``body``: an :class:`~anonymizer.body.anny_model.AnnyBody`)."""
        import torch

        from anonymizer.body.anny_model import PHENOTYPE_LABELS

        model = body._model
        missing = [k for k in PHENOTYPE_LABELS if k not in phenotype]
        if missing:
            raise StageError("package", "rig", f"phenotype lacks {missing}")
        unknown = [b for b in pose_bones if b not in body.bone_labels]
        if unknown:
            raise StageError("package", "rig", f"pose bones {unknown} are not bones of the body model")
        pheno = torch.tensor([[phenotype[k] for k in PHENOTYPE_LABELS]], dtype=model.dtype)
        with torch.no_grad():
            rest = body._rest(pheno)
            bind = rest["rest_bone_poses"]  # (1, J, 4, 4)
            identity = torch.eye(4, dtype=model.dtype).repeat(1, len(body.bone_labels), 1, 1)
            _, reference = model.get_bone_transforms(identity, bind)  # (1, J, 4, 4)
        bind_world = bind[0].double().cpu().numpy()
        reference_world = reference[0].double().cpu().numpy()
        parents = np.asarray(model.bone_parents, dtype=np.int64)
        if parents[0] != -1 or np.any(parents[1:] >= np.arange(1, len(parents))):
            raise StageError("package", "rig", "body-model bones are not ordered parents first")
        if not np.allclose(reference_world[0], np.eye(4)):
            # The root's delta is then its world pose, which local_transforms relies on.
            raise StageError("package", "rig", "the root's reference pose is not the identity")
        reference_local = reference_world.copy()
        reference_local[1:] = rigid_inverse(reference_world[parents[1:]]) @ reference_world[1:]
        return cls(
            joint_names=tuple(body.bone_labels),
            parents=parents,
            bind_world=bind_world,
            reference_local=reference_local,
            reference_rotation=reference_world[:, :3, :3].copy(),
            animated=np.array([0] + [body.bone_labels.index(b) for b in pose_bones], dtype=np.int64),
            rest_vertices=rest["rest_vertices"][0].double().cpu().numpy(),
            faces=body.faces.numpy().astype(np.int64),
            skin_weights=model.vertex_bone_weights.double().cpu().numpy(),
            skin_joints=model.vertex_bone_indices.long().cpu().numpy(),
        )

    @classmethod
    def from_smpl(
        cls, body, shape: dict[str, float], pose_bones: Sequence[str], corrective_components: int = SMPL_POSE_FEATURES
    ) -> SkeletonRig:
        """The rig of one SMPL-A subject (``body``: an :class:`~anonymizer.body.smpl.SMPLABody`).

        Args:
            shape: ``beta0..beta9`` and ``alpha`` (the fit track's ``phenotype``).
            pose_bones: the bones ``body_pose`` holds, each an SMPL joint name.
            corrective_components: pose-corrective blend shapes to keep: 207 keeps SMPL's
                correctives exactly, fewer keeps the leading principal directions of
                ``posedirs``, 0 none.

        Every non-zero skin weight is kept (SMPL has more than four per vertex), so skinning is
        exact.
        """
        import torch

        from anonymizer.body.smpl import SMPL_JOINT_NAMES

        missing = [k for k in body.shape_labels if k not in shape]
        if missing:
            raise StageError("package", "rig", f"SMPL-A shape lacks {missing}")
        names = tuple(body.pose_bones)
        unknown = [b for b in pose_bones if b not in names]
        if unknown:
            raise StageError("package", "rig", f"pose bones {unknown} are not joints of SMPL-A")
        if sorted(pose_bones) != sorted(names):
            # Correctives read every joint's rotation, so a fit must pose them all.
            raise StageError("package", "rig", f"an SMPL-A fit poses all {len(names)} joints, got {len(pose_bones)}")
        if not 0 <= corrective_components <= SMPL_POSE_FEATURES:
            raise StageError("package", "rig", f"corrective_components must be in 0..{SMPL_POSE_FEATURES}")
        parents = np.asarray(body.parents, dtype=np.int64)
        if parents[0] != -1 or np.any(parents[1:] >= np.arange(1, len(parents))):
            raise StageError("package", "rig", "SMPL joints are not ordered parents first")
        values = torch.tensor([[shape[k] for k in body.shape_labels]], dtype=body.dtype, device=body.device)
        with torch.no_grad():
            joints = body.rest_joints(values)[0].double().cpu().numpy()  # (24, 3)
            vertices = body.rest_vertices(values)[0].double().cpu().numpy()  # (V, 3)
        dense = body._weights.double().cpu().numpy()  # (V, 24)
        n_influences = max(1, int((dense > 0).sum(1).max()))
        order = np.argsort(-dense, axis=1, kind="stable")[:, :n_influences]
        weights = np.take_along_axis(dense, order, axis=1)
        weights = weights / weights.sum(1, keepdims=True)
        bind_world = rigid(np.broadcast_to(np.eye(3), (len(joints), 3, 3)), joints)
        reference_local = bind_world.copy()
        reference_local[1:, :3, 3] = joints[1:] - joints[parents[1:]]
        joint_names = SMPL_JOINT_NAMES[:1] + names
        posedirs = body._posedirs.double().cpu().numpy()  # (V, 3, 207)
        blend_shapes, basis = _pose_corrective_basis(posedirs, corrective_components)
        return cls(
            joint_names=joint_names,
            parents=parents,
            bind_world=bind_world,
            reference_local=reference_local,
            reference_rotation=np.broadcast_to(np.eye(3), (len(joints), 3, 3)).copy(),
            animated=np.array([0] + [names.index(b) + 1 for b in pose_bones], dtype=np.int64),
            rest_vertices=vertices,
            faces=body.faces.numpy().astype(np.int64),
            skin_weights=weights,
            skin_joints=order.astype(np.int64),
            body_model="smpl-a",
            body_to_y_up=np.eye(3),
            root_offset=joints[0].copy(),
            blend_shapes=blend_shapes,
            blend_basis=basis,
            corrective_bones=np.array([list(pose_bones).index(b) for b in names], dtype=np.int64),
        )

    def without_mesh(self) -> SkeletonRig:
        """This rig with its mesh, skin and blend shapes dropped: skeleton and animation only."""
        return replace(
            self, rest_vertices=None, faces=None, skin_weights=None, skin_joints=None,
            blend_shapes=None, blend_basis=None, corrective_bones=None,
        )

    @property
    def n_joints(self) -> int:
        return len(self.joint_names)

    @property
    def has_mesh(self) -> bool:
        return self.rest_vertices is not None

    @property
    def n_blend_shapes(self) -> int:
        return 0 if self.blend_shapes is None else len(self.blend_shapes)

    def blend_weights(self, body_pose: np.ndarray) -> np.ndarray:
        """(T, B) blend-shape weights of (T, A - 1, 3) poses: ``basis @ vec(R - I)``."""
        assert self.blend_basis is not None and self.corrective_bones is not None, "the rig has no blend shapes"
        rotations = rotvec_to_matrix(np.asarray(body_pose, dtype=np.float64)[:, self.corrective_bones])
        feature = (rotations - np.eye(3)).reshape(len(rotations), -1)  # (T, 207)
        return feature @ self.blend_basis.T

    def local_transforms(
        self, global_orient: np.ndarray, transl: np.ndarray, body_pose: np.ndarray
    ) -> np.ndarray:
        """(T, A, 4, 4) local transforms of the animated joints.

        Args:
            global_orient: (T, 3) axis-angle, radians, camera frame.
            transl: (T, 3) metres, camera frame.
            body_pose: (T, A - 1, 3) axis-angle per posed bone, radians.
        """
        body_pose = np.asarray(body_pose, dtype=np.float64)
        n = len(body_pose)
        if body_pose.shape[1:] != (len(self.animated) - 1, 3):
            raise StageError(
                "package", "rig", f"body_pose {body_pose.shape}, expected (T, {len(self.animated) - 1}, 3)"
            )
        out = np.empty((n, len(self.animated), 4, 4))
        out[:, 0] = rigid(rotvec_to_matrix(global_orient), np.asarray(transl, dtype=np.float64) + self.root_offset)
        bones = self.animated[1:]
        u = self.reference_rotation[bones]  # (A-1, 3, 3)
        delta = np.swapaxes(u, -1, -2)[None] @ rotvec_to_matrix(body_pose) @ u[None]  # (T, A-1, 3, 3)
        out[:, 1:] = self.reference_local[bones][None] @ rigid(delta)
        return out

    def world_transforms(self, local_animated: np.ndarray) -> np.ndarray:
        """(T, J, 4, 4) posed world pose of every joint from (T, A, 4, 4) animated locals."""
        n = len(local_animated)
        local = np.broadcast_to(self.reference_local, (n,) + self.reference_local.shape).copy()
        local[:, self.animated] = local_animated
        world = np.empty_like(local)
        world[:, 0] = local[:, 0]
        for j in range(1, self.n_joints):  # parents come first
            world[:, j] = world[:, self.parents[j]] @ local[:, j]
        return world

    def skinning_transforms(self, world: np.ndarray) -> np.ndarray:
        """(T, J, 4, 4) ``world @ bind^-1``: what moves a bind-pose point with each joint."""
        return world @ rigid_inverse(self.bind_world)[None]

    def skin(self, world: np.ndarray, blend_weights: np.ndarray | None = None) -> np.ndarray:
        """(T, V, 3) linear-blend-skinned vertices for (T, J, 4, 4) posed joint poses.

        ``blend_weights`` (T, B), when given, add the blend shapes to the rest mesh first.
        """
        assert self.has_mesh, "the rig has no mesh"
        transforms = self.skinning_transforms(world)  # (T, J, 4, 4)
        blend = np.einsum("vk,tvkij->tvij", self.skin_weights, transforms[:, self.skin_joints])
        rest = np.broadcast_to(self.rest_vertices, (len(world),) + self.rest_vertices.shape)
        if blend_weights is not None:
            rest = rest + np.einsum("tb,bvd->tvd", blend_weights, self.blend_shapes)
        return np.einsum("tvij,tvj->tvi", blend[..., :3, :3], rest) + blend[..., :3, 3]


def _pose_corrective_basis(posedirs: np.ndarray, components: int) -> tuple[np.ndarray | None, np.ndarray | None]:
    """(B, V, 3) blend shapes and (B, 207) basis keeping ``components`` of (V, 3, 207) posedirs.

    All 207: the correctives themselves, basis the identity. Fewer: the leading left singular
    vectors of ``posedirs`` scaled by their singular values, basis the right singular vectors,
    so ``blend_shapes.T @ basis`` is the best rank-``components`` approximation of ``posedirs``.
    """
    n_vertices, _, n_features = posedirs.shape
    if components == 0:
        return None, None
    if components >= n_features:
        return np.ascontiguousarray(np.moveaxis(posedirs, -1, 0)), np.eye(n_features)
    u, s, vt = np.linalg.svd(posedirs.reshape(n_vertices * 3, n_features), full_matrices=False)
    shapes = (u[:, :components] * s[:components]).T.reshape(components, n_vertices, 3)
    return np.ascontiguousarray(shapes), np.ascontiguousarray(vt[:components])
