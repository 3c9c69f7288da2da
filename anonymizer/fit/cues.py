"""Scale cues: what fixes a subject's size when 2D keypoints alone cannot.

From keypoints alone size and distance trade off (a child twice as far looks like one half the
size), so the fitted height follows the start age. Each cue below breaks that trade-off:

1. ``CAMERA_FLOOR``: a calibrated camera (intrinsics, extrinsics, floor plane). Feet that touch a
   known floor pin the body's distance, hence its size.
2. ``ROSTER_AGE`` / ``MEASURED_HEIGHT``: a subject roster gives age (and sex): a prior on the
   body model's age, and a height prior from the WHO growth references; a measured height is a
   tight height prior.
3. ``KEYPOINTS``: none of the above, as the AionHMR paper fits; the height is reported with the
   wide uncertainty it has.
"""

from __future__ import annotations

import json
import math
import tomllib
from enum import Enum
from pathlib import Path
from typing import Literal, NamedTuple

import numpy as np
import torch
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from anonymizer.core.errors import ConfigError, format_validation_error
from anonymizer.core.records import Camera


class ScaleCue(str, Enum):
    KEYPOINTS = "keypoints"
    ROSTER_AGE = "roster_age"
    MEASURED_HEIGHT = "measured_height"
    CAMERA_FLOOR = "camera_floor"


class Floor(NamedTuple):
    """The floor in the camera frame: a point ``x`` lies ``normal . x + offset`` metres above it.

    A named tuple, so a plain ``(n, d)`` pair converts with ``Floor(*pair)``.
    """

    normal: np.ndarray  # (3,) unit, pointing up
    offset: float

    def heights(self, points: torch.Tensor) -> torch.Tensor:
        """(...) heights in metres above the floor of (..., 3) camera-frame points."""
        return points @ torch.as_tensor(self.normal, dtype=points.dtype, device=points.device) + float(self.offset)


class SubjectPrior(BaseModel):
    """What the roster says about one tracked subject."""

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

    age_months: float | None = Field(None, ge=0, le=1500)
    age_sd_years: float | None = Field(None, gt=0, description="how sure the age is; default the fit's age_prior_sd_years")
    sex: Literal["female", "male"] | None = None
    height_m: float | None = Field(None, gt=0.3, lt=2.5, description="measured standing height")


class CalibratedCamera(BaseModel):
    """A lab's fixed camera: pinhole intrinsics, world-to-camera extrinsics and the floor.

    ``rotation``/``translation`` map world points to the OpenCV camera frame
    (x_cam = R x_world + t, metres). The floor is the world plane ``normal . x = offset`` with
    ``normal`` pointing up (default: the plane z = 0 of a z-up world).

    Every number must be finite: TOML reads ``nan`` and ``inf``, JSON ``NaN`` and ``Infinity``,
    and one of them would poison every projection (and cannot join a stage key).
    """

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

    fx: float = Field(gt=0)
    fy: float = Field(gt=0)
    cx: float
    cy: float
    rotation: tuple[tuple[float, float, float], tuple[float, float, float], tuple[float, float, float]] = ((1, 0, 0), (0, 1, 0), (0, 0, 1))
    translation: tuple[float, float, float] = (0.0, 0.0, 0.0)
    floor_normal: tuple[float, float, float] = (0.0, 0.0, 1.0)
    floor_offset: float = 0.0

    @model_validator(mode="after")
    def _check_rotation(self) -> "CalibratedCamera":
        r = np.asarray(self.rotation)
        if not np.allclose(r @ r.T, np.eye(3), atol=1e-4) or np.linalg.det(r) < 0:
            raise ValueError("rotation must be a proper rotation matrix (orthonormal, det +1)")
        if np.linalg.norm(self.floor_normal) < 1e-9:
            raise ValueError("floor_normal must not be zero")
        return self

    def camera(self, width: int, height: int) -> Camera:
        return Camera(fx=self.fx, fy=self.fy, cx=self.cx, cy=self.cy, width=width, height=height)

    def floor_in_camera(self) -> Floor:
        """The floor in the camera frame: a point's height above it is n . x + d."""
        r = np.asarray(self.rotation, dtype=np.float64)
        t = np.asarray(self.translation, dtype=np.float64)
        n_w = np.asarray(self.floor_normal, dtype=np.float64)
        scale = np.linalg.norm(n_w)
        n_w, offset = n_w / scale, self.floor_offset / scale
        n_c = r @ n_w
        # x_w = R^T (x_c - t): n_w . x_w - offset = n_c . x_c - n_c . t - offset
        return Floor(n_c, float(-(n_c @ t) - offset))


def load_calibration(path: str | Path) -> CalibratedCamera:
    """A camera calibration from TOML or JSON; every problem is named with the file."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError(f"cannot read the camera calibration ({exc.strerror})", path) from exc
    try:
        raw = json.loads(text) if path.suffix.lower() == ".json" else tomllib.loads(text)
    except (ValueError, tomllib.TOMLDecodeError) as exc:
        raise ConfigError(f"not valid {'JSON' if path.suffix.lower() == '.json' else 'TOML'} ({exc})", path) from exc
    try:
        return CalibratedCamera.model_validate(raw)
    except ValidationError as exc:
        raise ConfigError(format_validation_error(exc), path) from exc


def combine_sd(*sds: float | None) -> float:
    """SD of independent Gaussian estimates combined by inverse variance."""
    precisions = [1.0 / (s * s) for s in sds if s is not None and s > 0 and math.isfinite(s)]
    return (1.0 / sum(precisions)) ** 0.5 if precisions else float("nan")
