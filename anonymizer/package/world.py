"""A gravity-aligned world frame for a session whose camera and floor were calibrated.

The fit works in the source camera's frame (OpenCV axes: x right, y down, z forward), which is
not gravity-aligned: a tilted camera makes a child walking on level ground climb or sink. When
the steward gave a calibrated camera with its floor (:class:`~anonymizer.fit.cues.CalibratedCamera`,
whose floor the fit stage keeps as :data:`~anonymizer.fit.stage.FLOOR_FILE`, read back as a
:class:`~anonymizer.fit.cues.Floor`), the release also
states every trajectory in a ``world`` frame, as WHAM and GVHMR users expect both:

* z up, against gravity: gravity is (0, 0, -1); the floor is the plane z = 0, so z is the
  height above the floor, metres;
* y the camera's viewing direction laid flat on the floor, x = y cross z (the camera's right,
  levelled); a camera looking straight down takes its image-up direction for y instead;
* the origin on the floor under the subject's root (the body model's root joint: ``transl``
  for anny, ``transl`` + the pelvis offset for SMPL-A) at the session's first frame.

No calibration, no world frame: nothing is guessed from the pixels, and the release says the
frame is absent and why (:data:`NO_WORLD_REASON`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from anonymizer.release.layout import NO_WORLD_REASON, WORLD_FRAME as WORLD_FRAME_TEXT

WORLD = "world"
CAMERA = "camera"
GRAVITY_WORLD = (0.0, 0.0, -1.0)
__all__ = ["CAMERA", "GRAVITY_WORLD", "NO_WORLD_REASON", "WORLD", "WORLD_FRAME_TEXT", "WorldFrame", "world_frame"]


@dataclass(frozen=True, eq=False)
class WorldFrame:
    """``x_world = rotation @ x_camera + translation`` for one session, and the body's root offset.

    ``root_offset`` (3,) is what the body model adds to ``transl`` for its root joint's position
    (zero for anny, whose ``global_orient`` turns about the origin; the shaped pelvis for SMPL-A),
    so world-frame parameters pose the same mesh as the camera-frame ones.
    """

    rotation: np.ndarray  # (3, 3) world-from-camera
    translation: np.ndarray  # (3,) metres: the camera's position in the world
    root_offset: np.ndarray  # (3,) metres

    @property
    def matrix(self) -> np.ndarray:
        """(4, 4) world-from-camera transform."""
        out = np.eye(4)
        out[:3, :3], out[:3, 3] = self.rotation, self.translation
        return out

    def points(self, points: np.ndarray) -> np.ndarray:
        """(..., 3) camera-frame points in the world, float64 metres."""
        return np.asarray(points, np.float64) @ self.rotation.T + self.translation

    def orientations(self, global_orient: np.ndarray) -> np.ndarray:
        """(T, 3) world-frame axis-angle of (T, 3) camera-frame ``global_orient``, radians."""
        turned = Rotation.from_matrix(self.rotation) * Rotation.from_rotvec(np.asarray(global_orient, np.float64).reshape(-1, 3))
        return turned.as_rotvec()

    def translations(self, transl: np.ndarray) -> np.ndarray:
        """(T, 3) world-frame ``transl``: the root lands where the camera-frame one does."""
        return self.points(np.asarray(transl, np.float64) + self.root_offset) - self.root_offset

    def roots(self, transl: np.ndarray) -> np.ndarray:
        """(T, 3) world positions of the root joint; z is its height above the floor."""
        return self.points(np.asarray(transl, np.float64) + self.root_offset)


def world_frame(floor, first_transl: np.ndarray, root_offset: np.ndarray | None = None) -> WorldFrame:
    """The world frame of a session (see the module) from its floor and first frame's ``transl``.

    ``floor``: the calibrated floor in the camera frame (:class:`anonymizer.fit.cues.Floor`: a
    point's height above it is ``normal . x + offset``, ``normal`` unit and pointing up).
    """
    up = np.asarray(floor.normal, np.float64)
    if up.shape != (3,) or abs(float(np.linalg.norm(up)) - 1.0) > 1e-6:
        raise ValueError(f"the floor normal {up.tolist()} is not a unit 3-vector")
    offset = np.zeros(3) if root_offset is None else np.asarray(root_offset, np.float64)
    forward = np.array([0.0, 0.0, 1.0]) - up[2] * up  # the camera's z, flat on the floor
    if np.linalg.norm(forward) < 1e-6:  # looking straight down (or up): image-up is forward
        forward = np.array([0.0, -1.0, 0.0]) + up[1] * up
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, up)
    rotation = np.stack([right, forward, up])  # rows: the world axes in camera coordinates
    root = np.asarray(first_transl, np.float64) + offset
    below = root - (root @ up + float(floor.offset)) * up  # the root's foot on the floor, camera frame
    return WorldFrame(rotation=rotation, translation=-rotation @ below, root_offset=offset)
