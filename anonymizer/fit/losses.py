"""Loss terms of the fit: pure tensor functions, shapes in the docstrings."""

from __future__ import annotations

from typing import Callable

import torch


def project(points: torch.Tensor, fx: float, fy: float, cx: float, cy: float) -> torch.Tensor:
    """Pinhole projection of (B, K, 3) camera-frame points (metres) to (B, K, 2) pixels."""
    z = points[..., 2].clamp(min=1e-3)
    return torch.stack([fx * points[..., 0] / z + cx, fy * points[..., 1] / z + cy], dim=-1)


def geman_mcclure(residual_sq: torch.Tensor, sigma: float) -> torch.Tensor:
    """Geman-McClure robust penalty of squared residuals (px^2): sigma^2 r^2 / (sigma^2 + r^2)."""
    s2 = sigma * sigma
    return s2 * residual_sq / (s2 + residual_sq)


def reprojection_loss(
    projected: torch.Tensor, observed: torch.Tensor, confidence: torch.Tensor, penalty: Callable[[torch.Tensor], torch.Tensor]
) -> torch.Tensor:
    """Confidence-weighted robust 2D loss, summed over frames and keypoints.

    Args:
        projected: (B, K, 2) pixels.
        observed: (B, K, 2) pixels.
        confidence: (B, K) weights in [0, 1] (0 for missing keypoints).
        penalty: robust penalty of (B, K) squared residuals in px^2 (:func:`geman_mcclure`,
            :func:`bisquare` at the fit's scale).
    Returns:
        scalar loss in px^2.
    """
    residual_sq = ((projected - observed) ** 2).sum(-1)
    return (confidence * penalty(residual_sq)).sum()


def smoothness(joints: torch.Tensor, order: int = 1) -> torch.Tensor:
    """Sum of squared ``order``-th differences of joints over consecutive frames, (B, K, 3) ->
    scalar m^2: displacement (1) or change of displacement, acceleration (2)."""
    if joints.shape[0] <= order:
        return joints.new_zeros(())
    diff = joints
    for _ in range(order):
        diff = diff[1:] - diff[:-1]
    return (diff ** 2).sum()


def weighted_error_px(projected: torch.Tensor, observed: torch.Tensor, confidence: torch.Tensor) -> torch.Tensor:
    """(B,) confidence-weighted mean pixel distance (0 where no keypoint is usable)."""
    dist = ((projected - observed) ** 2).sum(-1).sqrt()
    total = confidence.sum(-1)
    return torch.where(total > 0, (confidence * dist).sum(-1) / total.clamp(min=1e-9), torch.zeros_like(total))


def bisquare(residual_sq: torch.Tensor, sigma: float, c: float) -> torch.Tensor:
    """Tukey's bisquare of squared residuals (px^2) at scale ``sigma`` and tuning constant ``c``.

    rho(u) = (c^2 / 6) (1 - (1 - (u/c)^2)^3) for |u| <= c, c^2 / 6 beyond, with u = r / sigma;
    scaled by sigma^2 so small residuals cost about r^2 / 2, like the Geman-McClure term.
    """
    u2 = residual_sq / (sigma * sigma)
    c2 = c * c
    inside = (c2 / 6) * (1 - (1 - (u2 / c2).clamp(max=1.0)) ** 3)
    return sigma * sigma * inside
