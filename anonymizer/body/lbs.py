"""Pure tensor kernels of a linear-blend-skinned body model (SMPL family).

The forward of such a model, written as the SMPL paper (Loper et al., SIGGRAPH Asia 2015)
defines it:

1. shaped rest mesh ``T + S @ beta``            (:func:`blend_shapes`)
2. rest joints regressed from the shaped mesh     (:func:`regress_joints`)
3. pose-corrective offsets ``P @ (R(theta) - I)`` (:func:`pose_blend_shapes`)
4. world transform of every joint down the tree   (:func:`kinematic_chain`)
5. each vertex moved by its weighted transforms   (:func:`linear_blend_skinning`)

:func:`articulate` chains 3-5. Nothing here holds state; the modules that own model files
(:mod:`anonymizer.body.smpl`) keep the arrays and call these. Lengths are in the model's units
(metres for SMPL), angles in radians. Leading batch dimensions of size 1 broadcast.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch

from anonymizer.body.kernels import dense_lbs, rigid_homogeneous, rotvec_to_rotmat

__all__ = [
    "articulate",
    "batch_rodrigues",
    "blend_shapes",
    "kinematic_chain",
    "linear_blend_skinning",
    "pose_blend_shapes",
    "pose_feature",
    "regress_joints",
]


def blend_shapes(coefficients: torch.Tensor, directions: torch.Tensor) -> torch.Tensor:
    """Per-vertex offsets of a linear shape space.

    Args:
        coefficients: (B, K) shape coefficients (SMPL's betas).
        directions: (V, 3, K) one displacement field per coefficient.
    Returns:
        (B, V, 3) offsets ``sum_k coefficients[b, k] * directions[:, :, k]``.
    """
    return torch.einsum("bk,vdk->bvd", coefficients, directions)


def regress_joints(regressor: torch.Tensor, vertices: torch.Tensor) -> torch.Tensor:
    """Joint locations as fixed linear combinations of vertices.

    Args:
        regressor: (J, V) weights, rows summing to 1 (SMPL's ``J_regressor``, densified).
        vertices: (B, V, 3).
    Returns:
        (B, J, 3).
    """
    return torch.einsum("jv,bvd->bjd", regressor, vertices)


def batch_rodrigues(rotvec: torch.Tensor) -> torch.Tensor:
    """(..., 3) axis-angle, radians -> (..., 3, 3) rotation matrices; finite gradient at zero.

    One implementation serves every body model: this is :func:`anonymizer.body.kernels.rotvec_to_rotmat`.
    """
    return rotvec_to_rotmat(rotvec)


def pose_feature(rotmats: torch.Tensor) -> torch.Tensor:
    """SMPL's pose-corrective feature: every non-root rotation minus the identity, flattened.

    Args:
        rotmats: (B, J, 3, 3) local joint rotations, joint 0 the root.
    Returns:
        (B, (J - 1) * 9), row-major per joint; zero in the rest pose.
    """
    eye = torch.eye(3, dtype=rotmats.dtype, device=rotmats.device)
    return (rotmats[:, 1:] - eye).flatten(1)


def pose_blend_shapes(rotmats: torch.Tensor, posedirs: torch.Tensor) -> torch.Tensor:
    """Pose-corrective offsets of the rest mesh.

    Args:
        rotmats: (B, J, 3, 3) local joint rotations.
        posedirs: (V, 3, (J - 1) * 9) SMPL's ``posedirs`` as stored in its files.
    Returns:
        (B, V, 3), zero in the rest pose.
    """
    return torch.einsum("bp,vdp->bvd", pose_feature(rotmats), posedirs)


def kinematic_chain(
    rotmats: torch.Tensor, rest_joints: torch.Tensor, parents: Sequence[int]
) -> tuple[torch.Tensor, torch.Tensor]:
    """Pose a skeleton: world placement of every joint and the transform that skins with it.

    Joint ``j`` rotates by ``rotmats[:, j]`` about its own rest location, in its parent's frame;
    the root rotates about its rest location too (SMPL's convention for ``global_orient``).

    Args:
        rotmats: (B, J, 3, 3) local rotations.
        rest_joints: (1 or B, J, 3) rest-pose joint locations.
        parents: (J,) parent index of each joint, -1 for the root (index 0); every parent comes
            before its children.
    Returns:
        ``posed_joints`` (B, J, 3) and ``skinning`` (B, J, 4, 4): the rigid map taking a rest-pose
        point attached to joint ``j`` to its posed place.
    """
    batch, n_joints = rotmats.shape[:2]
    rest = rest_joints.expand(batch, n_joints, 3)
    world_rot: list[torch.Tensor] = []
    world_pos: list[torch.Tensor] = []
    for j in range(n_joints):
        p = parents[j]
        if p < 0:
            world_rot.append(rotmats[:, j])
            world_pos.append(rest[:, j])
        else:
            offset = (rest[:, j] - rest[:, p])[..., None]  # (B, 3, 1) bone in the parent's rest frame
            world_rot.append(world_rot[p] @ rotmats[:, j])
            world_pos.append(world_pos[p] + (world_rot[p] @ offset)[..., 0])
    rot = torch.stack(world_rot, 1)  # (B, J, 3, 3)
    pos = torch.stack(world_pos, 1)  # (B, J, 3)
    # x -> R (x - rest_j) + pos_j, so a point at the rest joint lands on the posed joint.
    skin_transl = pos - (rot @ rest[..., None])[..., 0]
    return pos, rigid_homogeneous(rot, skin_transl)


def linear_blend_skinning(points: torch.Tensor, weights: torch.Tensor, transforms: torch.Tensor) -> torch.Tensor:
    """Move each point by the weight-blended rigid transforms of its joints.

    Args:
        points: (1 or B, V, 3) rest-pose positions (shaped and pose-corrected).
        weights: (V, J) skinning weights, rows summing to 1.
        transforms: (B, J, 4, 4) skinning transforms from :func:`kinematic_chain`.
    Returns:
        (B, V, 3) posed positions.

    The same product anny's skinning uses: :func:`anonymizer.body.kernels.dense_lbs`.
    """
    return dense_lbs(points, weights, transforms)


def articulate(
    rest_points: torch.Tensor,
    rest_joints: torch.Tensor,
    rotmats: torch.Tensor,
    parents: Sequence[int],
    weights: torch.Tensor,
    posedirs: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Steps 3-5 of the forward for a set of points (all vertices, or the few a loss reads).

    Args:
        rest_points: (1 or B, S, 3) shaped rest positions of the points.
        rest_joints: (1 or B, J, 3) rest joints regressed from the whole shaped mesh.
        rotmats: (B, J, 3, 3) local rotations, joint 0 the root.
        parents: (J,) as :func:`kinematic_chain` takes them.
        weights: (S, J) skinning weights of those points.
        posedirs: (S, 3, (J - 1) * 9) pose-corrective directions of those points.
    Returns:
        ``points`` (B, S, 3) and ``joints`` (B, J, 3), posed.
    """
    posed_joints, skinning = kinematic_chain(rotmats, rest_joints, parents)
    corrected = rest_points + pose_blend_shapes(rotmats, posedirs)  # (B, S, 3)
    return linear_blend_skinning(corrected, weights, skinning), posed_joints
