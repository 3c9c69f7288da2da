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

Frames: joint transforms and vertices are in the fit's frame (metres, OpenCV camera axes: x
right, y down, z forward); the bind pose is in anny's body frame (metres, z up). Writers that
need a Y-up frame rotate the whole skeleton by :data:`CV_TO_Y_UP` at its root.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np
from scipy.spatial.transform import Rotation

from anonymizer.core.errors import StageError

# OpenCV camera axes -> Y-up axes (x right, y up, z backward): 180 degrees about x.
CV_TO_Y_UP = np.diag([1.0, -1.0, -1.0, 1.0])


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
        rest_vertices: (V, 3) the mesh in the bind pose, body frame, metres.
        faces: (F, 3) int vertex indices.
        skin_weights: (V, K) float, rows sum to 1.
        skin_joints: (V, K) int joint index of each weight.
    """

    joint_names: tuple[str, ...]
    parents: np.ndarray
    bind_world: np.ndarray
    reference_local: np.ndarray
    reference_rotation: np.ndarray
    animated: np.ndarray
    rest_vertices: np.ndarray
    faces: np.ndarray
    skin_weights: np.ndarray
    skin_joints: np.ndarray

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

    @property
    def n_joints(self) -> int:
        return len(self.joint_names)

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
        out[:, 0] = rigid(rotvec_to_matrix(global_orient), np.asarray(transl, dtype=np.float64))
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

    def skin(self, world: np.ndarray) -> np.ndarray:
        """(T, V, 3) linear-blend-skinned vertices for (T, J, 4, 4) posed joint poses."""
        transforms = self.skinning_transforms(world)  # (T, J, 4, 4)
        blend = np.einsum("vk,tvkij->tvij", self.skin_weights, transforms[:, self.skin_joints])
        return np.einsum("tvij,vj->tvi", blend[..., :3, :3], self.rest_vertices) + blend[..., :3, 3]
