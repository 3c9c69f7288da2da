"""Scene helpers shared by the fit tests (a module, not a test file)."""

from __future__ import annotations

import torch
from scipy.spatial.transform import Rotation

from anonymizer.body.kernels import rotvec_to_rotmat


def turned(body, yaw: float, frames: int) -> torch.Tensor:
    """(T, 3) upright orientations turned by ``yaw`` radians about the camera's vertical."""
    facing = rotvec_to_rotmat(body.camera_facing_orient(1))[0].double().numpy()
    rotation = Rotation.from_euler("y", yaw).as_matrix() @ facing
    return torch.tensor(Rotation.from_matrix(rotation).as_rotvec(), dtype=torch.float32).repeat(frames, 1)
