"""Configuration of the fit stage (AionHMR-a, first version, on the anny body model)."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field


class FitConfig(BaseModel):
    """Two-stage L-BFGS fit of a body model to tracked 2D keypoints.

    Stage 1 optimises global orientation and root translation; stage 2 adds body pose and the
    phenotype (one shape per track over the clip). The data term is a Geman-McClure robust 2D
    reprojection loss weighted by keypoint confidence.
    """

    model_config = ConfigDict(frozen=True, extra="forbid")

    body_model: Literal["anny"] = "anny"
    device: str = Field("cpu", description="torch device: cpu, cuda, cuda:1 ...")
    focal_length_px: float | None = Field(None, gt=0, description="pinhole focal length; default from fov_deg")
    fov_deg: float = Field(60.0, gt=1, lt=179, description="horizontal field of view used without a focal length")
    stage1_iterations: int = Field(30, ge=0)
    stage2_iterations: int = Field(60, ge=0)
    lbfgs_lr: float = Field(1.0, gt=0)
    lbfgs_history: int = Field(20, ge=1)
    robust_sigma_px: float = Field(100.0, gt=0, description="Geman-McClure scale")
    weight_data: float = Field(0.001, ge=0)
    weight_pose: float = Field(0.04, ge=0, description="L2 prior on per-bone rotations")
    weight_shape: float = Field(0.05, ge=0, description="L2 prior of the phenotype towards its start")
    weight_smooth: float = Field(5.0, ge=0, description="joint smoothness over consecutive frames, per m^2")
    init_age_years: float = Field(6.0, ge=0, le=90, description="age the phenotype starts from (a child)")
    min_keypoint_confidence: float = Field(0.3, ge=0, le=1, description="keypoints below count as missing")
    min_visible_keypoints: int = Field(6, ge=1, description="frames with fewer usable keypoints are interpolated")
