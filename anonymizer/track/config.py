"""Configuration of the tracker."""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field


class TrackConfig(BaseModel):
    """Frame-to-frame association by box IoU and keypoint distance (Hungarian matching)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    min_score: float = Field(0.3, ge=0, le=1, description="detections below are ignored")
    iou_weight: float = Field(0.5, ge=0, le=1, description="share of IoU in the match cost; the rest is keypoint similarity")
    max_cost: float = Field(0.8, gt=0, le=1, description="matches costlier than this start a new track")
    max_gap_frames: int = Field(15, ge=0, description="a track unseen for longer ends")
    min_track_frames: int = Field(3, ge=1, description="shorter tracks are reported as dropped fragments")
