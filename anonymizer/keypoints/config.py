"""Configuration of the keypoints stage."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field


class KeypointsConfig(BaseModel):
    """Which 2D keypoint detector runs, and how its output is filtered."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    detector: Literal["mediapipe-blazepose"] = "mediapipe-blazepose"
    # The mediapipe wheel ships only pose_landmark_full.tflite (complexity 1); 0 and 2 download.
    model_complexity: Literal[1] = 1
    min_detection_confidence: float = Field(
        default=0.5, ge=0, le=1, description="a person is reported only above this detector score"
    )
    min_keypoint_confidence: float = Field(
        default=0.0, ge=0, le=1, description="keypoint confidences below this are set to 0"
    )
