"""The messages of a subject's MCAP shard, as typed models with versioned JSON schemas.

Each model names its schema (``SCHEMA_NAME``) and version (``SCHEMA_VERSION``). The JSON schema
that :func:`message_json_schema` derives from a model is embedded in every MCAP file that uses it,
so a shard can be checked without this code; the golden files under ``tests/golden/`` fail a test
when a model changes without its version changing.

Coordinates are those of the fit: metres, OpenCV camera frame (x right, y down, z forward).
Times are seconds from the start of the clip (``frame / fps``), never wall-clock times.
"""

from __future__ import annotations

from typing import Any, ClassVar

from pydantic import BaseModel, ConfigDict, Field

SCHEMA_ID_PREFIX = "https://anonymizer.invalid/schemas/"
JSON_SCHEMA_DIALECT = "https://json-schema.org/draft/2020-12/schema"

Vec3 = tuple[float, float, float]


class _Message(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

    SCHEMA_NAME: ClassVar[str]
    SCHEMA_VERSION: ClassVar[str]


class BodyParamsMessage(_Message):
    """Fitted body-model parameters of one subject in one frame (topic ``/body/params``)."""

    SCHEMA_NAME: ClassVar[str] = "anonymizer.BodyParams"
    SCHEMA_VERSION: ClassVar[str] = "1.0.0"

    clip_id: str = Field(description="pseudonymous clip id")
    subject_id: str = Field(description="pseudonymous subject id")
    frame: int = Field(ge=0, description="frame index in the clip, from 0")
    time_s: float = Field(ge=0, description="seconds from the clip start, frame / fps")
    body_model: str = Field(description="body model the parameters belong to")
    pose_bones: list[str] = Field(description="bones whose rotations body_pose holds, in order")
    phenotype: dict[str, float] = Field(description="body-model shape parameters (whole clip)")
    global_orient: Vec3 = Field(description="axis-angle, radians, camera frame")
    transl: Vec3 = Field(description="metres, camera frame")
    body_pose: list[float] = Field(
        description="axis-angle per bone of pose_bones, 3 values each, radians"
    )
    joints3d: list[Vec3] = Field(description="keypoints in metres, camera frame")
    reprojection_error_px: float = Field(ge=0, description="confidence-weighted mean 2D error")
    observed: bool = Field(description="False where the frame was interpolated, not fitted")


class Keypoints2DMessage(_Message):
    """2D keypoints of one subject in one frame (topic ``/keypoints/2d``)."""

    SCHEMA_NAME: ClassVar[str] = "anonymizer.Keypoints2D"
    SCHEMA_VERSION: ClassVar[str] = "1.0.0"

    clip_id: str = Field(description="pseudonymous clip id")
    subject_id: str = Field(description="pseudonymous subject id")
    frame: int = Field(ge=0, description="frame index in the clip, from 0")
    time_s: float = Field(ge=0, description="seconds from the clip start, frame / fps")
    keypoint_names: list[str] = Field(description="names of the keypoints, in order")
    keypoints: list[Vec3] = Field(
        description="(x px, y px, confidence 0-1) per keypoint, in keypoint_names order"
    )
    image_width: int = Field(gt=0, description="pixels")
    image_height: int = Field(gt=0, description="pixels")


MESSAGE_MODELS: tuple[type[_Message], ...] = (BodyParamsMessage, Keypoints2DMessage)
MODELS_BY_SCHEMA_NAME: dict[str, type[_Message]] = {m.SCHEMA_NAME: m for m in MESSAGE_MODELS}


def schema_id(name: str, version: str) -> str:
    """The ``$id`` of a schema: ``https://anonymizer.invalid/schemas/<name>/<version>``."""
    return f"{SCHEMA_ID_PREFIX}{name}/{version}"


def schema_version_from_id(value: str) -> str | None:
    """The version part of one of our schema ids, or None for any other id."""
    if not value.startswith(SCHEMA_ID_PREFIX):
        return None
    _, _, version = value[len(SCHEMA_ID_PREFIX):].rpartition("/")
    return version or None


def message_json_schema(model: type[_Message]) -> dict[str, Any]:
    """The JSON schema (draft 2020-12) of a message model, with its ``$id`` and ``title``."""
    schema = model.model_json_schema()
    schema["$schema"] = JSON_SCHEMA_DIALECT
    schema["$id"] = schema_id(model.SCHEMA_NAME, model.SCHEMA_VERSION)
    schema["title"] = model.SCHEMA_NAME
    return schema
