"""The estimator network: a per-frame encoder, pooled over a window, with shape and pose heads.

Shape (anny's phenotype and the standing height) is one per person, so it is read from the
frames pooled (mean and max over the window's valid frames); orientation and pose are per frame,
read from each frame's code next to the pooled one. Every shape target comes with a log-variance
(a Gaussian negative log-likelihood trains both), which the estimate reports, calibrated, as its
uncertainty.
"""

from __future__ import annotations

import torch
from torch import nn

from anonymizer.estimate.features import FEATURES

# Shape targets, in this order: anny's age parameter, log standing height (m), then anny's
# gender, muscle, weight and proportions parameters.
SHAPE_TARGETS: tuple[str, ...] = ("age", "log_height", "gender", "muscle", "weight", "proportions")
N_BONES = 16  # anny's POSE_BONES
ORIENT_DIMS = 6  # the first two columns of the rotation matrix


class EstimatorNet(nn.Module):
    """Keypoint windows to shape (mean, log-variance), orientation and pose.

    Args:
        hidden: width of the frame encoder and the heads.
    """

    def __init__(self, hidden: int = 256):
        super().__init__()
        self.hidden = hidden
        self.encoder = nn.Sequential(
            nn.Linear(FEATURES, hidden), nn.SiLU(), nn.Linear(hidden, hidden), nn.SiLU(), nn.Linear(hidden, hidden), nn.SiLU()
        )
        self.shape_head = nn.Sequential(nn.Linear(2 * hidden, hidden), nn.SiLU(), nn.Linear(hidden, 2 * len(SHAPE_TARGETS)))
        self.pose_head = nn.Sequential(nn.Linear(3 * hidden, hidden), nn.SiLU(), nn.Linear(hidden, ORIENT_DIMS + 3 * N_BONES))

    def forward(self, features: torch.Tensor, mask: torch.Tensor) -> dict[str, torch.Tensor]:
        """
        Args:
            features: (N, T, FEATURES) from :func:`anonymizer.estimate.features.normalise`.
            mask: (N, T) bool, the window's valid frames (at least one per row).
        Returns:
            ``shape_mean`` and ``shape_logvar`` (N, 6) in standardised target units,
            ``orient6d`` (N, T, 6) and ``body_pose`` (N, T, 16, 3) axis-angle, radians.
        """
        code = self.encoder(features)  # (N, T, H)
        weight = mask.to(code.dtype)[..., None]
        mean = (code * weight).sum(1) / weight.sum(1).clamp(min=1.0)
        peak = torch.where(mask[..., None], code, torch.full_like(code, -1e4)).amax(1)
        pooled = torch.cat([mean, peak], -1)  # (N, 2H)
        shape = self.shape_head(pooled)
        k = len(SHAPE_TARGETS)
        per_frame = self.pose_head(torch.cat([code, pooled[:, None].expand(-1, code.shape[1], -1)], -1))
        return {
            "shape_mean": shape[:, :k],
            "shape_logvar": shape[:, k:].clamp(-12.0, 6.0),
            "orient6d": per_frame[..., :ORIENT_DIMS],
            "body_pose": per_frame[..., ORIENT_DIMS:].reshape(per_frame.shape[0], per_frame.shape[1], N_BONES, 3),
        }


def orient6d_to_rotmat(six: torch.Tensor) -> torch.Tensor:
    """(..., 3, 3) rotations from (..., 6) two columns, by Gram-Schmidt (Zhou et al., CVPR 2019)."""
    a, b = six[..., :3], six[..., 3:]
    x = nn.functional.normalize(a, dim=-1)
    y = nn.functional.normalize(b - (x * b).sum(-1, keepdim=True) * x, dim=-1)
    z = torch.cross(x, y, dim=-1)
    return torch.stack([x, y, z], dim=-1)


def rotmat_to_orient6d(rotmat: torch.Tensor) -> torch.Tensor:
    """(..., 6) the first two columns of (..., 3, 3) rotations."""
    return torch.cat([rotmat[..., :, 0], rotmat[..., :, 1]], -1)
