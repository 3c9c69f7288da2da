"""Typed records passed between stages, and the keypoint layout every stage uses.

Records are written as JSON lines, one per frame, so a stage streams them and memory stays flat in
video length. Keys are deterministic: ``clip_id`` / ``frame`` / ``track_id``. No record holds a
source file name, path, timestamp or pixel.
"""

from __future__ import annotations

from enum import Enum
from pathlib import Path
from typing import Iterable, Iterator, TypeVar

from pydantic import BaseModel, ConfigDict, Field

# COCO-17 followed by six foot points, in the order of anny's COCO keypoint regressor.
KEYPOINT_NAMES: tuple[str, ...] = (
    "nose", "left_eye", "right_eye", "left_ear", "right_ear",
    "left_shoulder", "right_shoulder", "left_elbow", "right_elbow", "left_wrist", "right_wrist",
    "left_hip", "right_hip", "left_knee", "right_knee", "left_ankle", "right_ankle",
    "left_big_toe", "right_big_toe", "left_small_toe", "right_small_toe", "left_heel", "right_heel",
)  # fmt: skip
NUM_KEYPOINTS = len(KEYPOINT_NAMES)
COCO17 = slice(0, 17)
FACE_KEYPOINTS = (0, 1, 2, 3, 4)

_Record = TypeVar("_Record", bound=BaseModel)


class _Frozen(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")


class SourceKind(str, Enum):
    VIDEO = "video"
    IMAGE = "image"
    IMAGE_FOLDER = "image_folder"


class ClipInfo(_Frozen):
    """What ingest learns about one source, under its pseudonym only."""

    clip_id: str = Field(description="pseudonymous clip id (HMAC of the source content)")
    kind: SourceKind
    fps: float = Field(gt=0, description="frames per second; 1.0 for still images")
    width: int = Field(gt=0, description="pixels")
    height: int = Field(gt=0, description="pixels")
    n_frames: int = Field(gt=0)
    duration_s: float = Field(ge=0, description="seconds")


class Camera(_Frozen):
    """Pinhole camera at the origin, OpenCV axes (x right, y down, z forward), pixels."""

    fx: float = Field(gt=0)
    fy: float = Field(gt=0)
    cx: float
    cy: float
    width: int = Field(gt=0)
    height: int = Field(gt=0)


class Person2D(_Frozen):
    """One person seen in one frame."""

    box: tuple[float, float, float, float] = Field(description="x0, y0, x1, y1 in pixels")
    score: float = Field(ge=0, le=1)
    keypoints: list[tuple[float, float, float]] = Field(
        min_length=NUM_KEYPOINTS,
        max_length=NUM_KEYPOINTS,
        description="(x px, y px, confidence 0-1) in KEYPOINT_NAMES order",
    )


class FrameDetections(_Frozen):
    frame: int = Field(ge=0)
    persons: list[Person2D]


class TrackedPerson(_Frozen):
    track_id: int = Field(ge=0)
    person: Person2D


class TrackedFrame(_Frozen):
    frame: int = Field(ge=0)
    persons: list[TrackedPerson]


class FitFrame(_Frozen):
    """Fitted body parameters of one track in one frame (camera coordinates, metres)."""

    track_id: int = Field(ge=0)
    frame: int = Field(ge=0)
    global_orient: tuple[float, float, float] = Field(description="axis-angle, radians, camera frame")
    transl: tuple[float, float, float] = Field(description="metres, camera frame")
    body_pose: list[float] = Field(description="axis-angle per posed bone (FitTrack.pose_bones), radians")
    joints3d: list[tuple[float, float, float]] = Field(description="keypoints in metres, camera frame")
    reprojection_error_px: float = Field(ge=0, description="confidence-weighted mean 2D error")
    observed: bool = Field(description="False where the frame had no usable detection and was interpolated")
    joints_observed: list[bool] | None = Field(
        default=None,
        description="per keypoint (KEYPOINT_NAMES order): True where the fit used a detection of it (on the image, "
        "confident, consistent over time and with the body); False where the priors and neighbouring frames placed it "
        "(out of view, rejected, or the frame interpolated); None in fits made before it was recorded",
    )


class FitTrack(_Frozen):
    """Per-track results of a fit: one shape over the whole clip."""

    track_id: int = Field(ge=0)
    subject_id: str = Field(description="pseudonymous subject id")
    body_model: str
    pose_bones: list[str] = Field(description="bones whose rotations FitFrame.body_pose holds, in order")
    phenotype: dict[str, float] = Field(description="body-model shape parameters")
    age_years: float | None = Field(default=None, description="apparent age from the body model")
    age_sd_years: float | None = Field(default=None, ge=0, description="one-SD uncertainty of age_years, where known")
    adult_probability: float | None = Field(
        default=None, ge=0, le=1, description="the keypoint estimator's probability that the person is 16 or older (an adult's proportions)"
    )
    height_m: float = Field(gt=0, description="rest-pose standing height")
    height_sd_m: float = Field(ge=0, description="one-SD uncertainty of height_m")
    scale_cues: list[str] = Field(description="what fixed the size: keypoints, roster_age, measured_height, camera_floor")
    focal_scale: float = Field(1.0, gt=0, description="fitted camera scale (1 when not optimised)")
    first_frame: int
    last_frame: int
    n_frames: int
    mean_reprojection_error_px: float


def write_jsonl(path: Path, records: Iterable[BaseModel]) -> int:
    """Write records one per line; return how many."""
    count = 0
    with open(path, "w", encoding="utf-8") as handle:
        for record in records:
            handle.write(record.model_dump_json())
            handle.write("\n")
            count += 1
    return count


def read_jsonl(path: Path, model: type[_Record]) -> Iterator[_Record]:
    """Stream records of one type back, line by line."""
    with open(path, encoding="utf-8") as handle:
        for line in handle:
            if line.strip():
                yield model.model_validate_json(line)


class Role(str, Enum):
    """What a tracked person is to the release."""

    CHILD = "child"  # a child to release (with consent)
    ADULT = "adult"  # an adult, left out
    OTHER = "other"  # a robot, a picture of a person, a passer-by: left out
    UNASSIGNED = "unassigned"  # no roster entry and no usable proposal


class RoleBasis(str, Enum):
    ROSTER = "roster"  # the steward's roster maps this track
    OVERRIDE = "override"  # the steward's per-clip override file says so
    PROPOSED = "proposed"  # proposed from apparent size/age; needs a steward's confirmation
    NONE = "none"


class TrackRole(_Frozen):
    """The role of one fitted track. Packaging releases only confirmed, consented children."""

    track_id: int = Field(ge=0)
    subject_id: str = Field(description="pseudonymous subject id")
    role: Role
    basis: RoleBasis
    confirmed: bool = Field(description="True only when the roster or an override assigned the role")
    consented: bool = Field(description="the roster records consent for this subject's release")
    apparent_age_years: float | None = None
    role_confidence: float | None = Field(
        default=None, ge=0, le=1, description="a proposed child/adult role: the keypoint estimator's probability of it"
    )
