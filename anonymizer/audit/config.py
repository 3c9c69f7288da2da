"""Configuration of the audit stage."""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field


class AuditConfig(BaseModel):
    """Kinematic fidelity gates and privacy checks."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    min_pck_010: float = Field(0.7, ge=0, le=1, description="a track passes when PCK@0.1 reaches this")
    min_keypoint_confidence: float = Field(0.3, ge=0, le=1, description="keypoints of the original counted in PCK")
    body_keypoints_only: bool = Field(True, description="PCK on the 12 body joints (no face, no feet)")
