"""Pure tensor kernels used by the body models: rotations and sparse linear-blend skinning."""

from __future__ import annotations

import torch


def rotvec_to_rotmat(rotvec: torch.Tensor) -> torch.Tensor:
    """Rodrigues' formula, differentiable at zero.

    Args:
        rotvec: (..., 3) axis-angle, radians.
    Returns:
        (..., 3, 3) rotation matrices.
    """
    theta2 = (rotvec * rotvec).sum(-1, keepdim=True)[..., None]  # (..., 1, 1)
    # Taylor series below 1e-8 rad^2 keeps the gradient finite at the identity.
    small = theta2 < 1e-8
    theta2_safe = torch.where(small, torch.ones_like(theta2), theta2)
    theta = torch.sqrt(theta2_safe)
    a = torch.where(small, 1 - theta2 / 6, torch.sin(theta) / theta)
    b = torch.where(small, 0.5 - theta2 / 24, (1 - torch.cos(theta)) / theta2_safe)
    x, y, z = rotvec.unbind(-1)
    zero = torch.zeros_like(x)
    k = torch.stack([zero, -z, y, z, zero, -x, -y, x, zero], dim=-1).reshape(rotvec.shape[:-1] + (3, 3))
    eye = torch.eye(3, dtype=rotvec.dtype, device=rotvec.device).expand_as(k)
    return eye + a * k + b * (k @ k)


def rotmat_to_rotvec(rotmat: torch.Tensor) -> torch.Tensor:
    """Inverse of :func:`rotvec_to_rotmat` for (..., 3, 3) matrices (not differentiated)."""
    from scipy.spatial.transform import Rotation

    flat = rotmat.detach().cpu().double().reshape(-1, 3, 3).numpy()
    out = Rotation.from_matrix(flat).as_rotvec()
    return torch.as_tensor(out, dtype=rotmat.dtype, device=rotmat.device).reshape(rotmat.shape[:-2] + (3,))


def rigid_homogeneous(rotmat: torch.Tensor, transl: torch.Tensor | None = None) -> torch.Tensor:
    """(..., 3, 3) rotations and (..., 3) translations -> (..., 4, 4) homogeneous transforms."""
    out = torch.zeros(rotmat.shape[:-2] + (4, 4), dtype=rotmat.dtype, device=rotmat.device)
    out[..., :3, :3] = rotmat
    if transl is not None:
        out[..., :3, 3] = transl
    out[..., 3, 3] = 1
    return out


def sparse_lbs(
    rest_points: torch.Tensor,
    bone_weights: torch.Tensor,
    bone_indices: torch.Tensor,
    bone_transforms: torch.Tensor,
) -> torch.Tensor:
    """Linear blend skinning of a subset of vertices with up to K bones each.

    Args:
        rest_points: (1 or B, S, 3) rest positions, metres.
        bone_weights: (S, K) skinning weights (rows sum to 1).
        bone_indices: (S, K) bone index of each weight.
        bone_transforms: (B, J, 4, 4) skinning transforms (posed bone pose @ inverse rest pose).
    Returns:
        (B, S, 3) posed positions.
    """
    gathered = bone_transforms[:, bone_indices.long()]  # (B, S, K, 4, 4)
    blend = (bone_weights[None, :, :, None, None] * gathered).sum(2)  # (B, S, 4, 4)
    pts = rest_points.expand(bone_transforms.shape[0], -1, -1)
    return (blend[..., :3, :3] @ pts[..., None])[..., 0] + blend[..., :3, 3]


def dense_lbs(rest_points: torch.Tensor, weights: torch.Tensor, bone_transforms: torch.Tensor) -> torch.Tensor:
    """Linear blend skinning as one matrix product over the bones (fast on CPU and GPU).

    Args:
        rest_points: (1 or B, S, 3) rest positions, metres.
        weights: (S, J) dense skinning weights over the J bones of ``bone_transforms``.
        bone_transforms: (B, J, 4, 4) skinning transforms.
    Returns:
        (B, S, 3) posed positions.
    """
    batch, bones = bone_transforms.shape[:2]
    blend = (weights @ bone_transforms[:, :, :3, :].reshape(batch, bones, 12)).reshape(batch, -1, 3, 4)
    pts = rest_points.expand(batch, -1, -1)
    return (blend[..., :3] @ pts[..., None])[..., 0] + blend[..., 3]


def regressed_lbs(
    rest_points: torch.Tensor, weights: torch.Tensor, regressor: torch.Tensor, bone_transforms: torch.Tensor
) -> torch.Tensor:
    """Keypoints regressed from LBS-posed vertices, without posing the vertices.

    Skinning and the keypoint regressor are both linear, so keypoint k is
    sum_j T_j M_kj with M_kj = sum_s R_ks W_sj [v_s; 1]: M depends on the rest shape only, and
    the per-frame work is (K x J) instead of (S x J). Exact, not an approximation.

    Args:
        rest_points: (1 or B, S, 3) rest positions, metres: one rest shape for every frame, or
            one per frame (several subjects posed in one batch).
        weights: (S, J) dense skinning weights.
        regressor: (K, S) keypoint regressor over the same S vertices.
        bone_transforms: (B, J, 4, 4) skinning transforms.
    Returns:
        (B, K, 3) posed keypoints.
    """
    hom = torch.cat([rest_points, torch.ones_like(rest_points[..., :1])], dim=-1)  # (1 or B, S, 4)
    if hom.shape[0] == 1:
        moments = torch.einsum("ksc,sj->kjc", regressor[:, :, None] * hom[0][None], weights)  # (K, J, 4)
        return torch.einsum("bjrc,kjc->bkr", bone_transforms[:, :, :3, :], moments)
    moments = torch.einsum("ks,bsc,sj->bkjc", regressor, hom, weights)  # (B, K, J, 4)
    return torch.einsum("bjrc,bkjc->bkr", bone_transforms[:, :, :3, :], moments)
