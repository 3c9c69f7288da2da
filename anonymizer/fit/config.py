"""Configuration of the fit stage (AionHMR-a on the anny body model)."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field


class FitConfig(BaseModel):
    """Two-stage L-BFGS fit of a body model to tracked 2D keypoints.

    Stage 1 optimises global orientation and root translation; stage 2 adds body pose and the
    phenotype (one shape per track over the clip) and, optionally, a camera scale. The data term
    is a robust 2D reprojection loss weighted by keypoint confidence. Scale cues (a calibrated
    camera with its floor, a roster's age, sex and height) are given per run, not here.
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
    lbfgs_inner_iterations: int = Field(
        1, ge=1, description="L-BFGS iterations per optimiser step; stage*_iterations count steps (the official config runs 20)"
    )
    lbfgs_max_eval_factor: float = Field(1.25, ge=1, description="L-BFGS function evaluations per iteration at most")
    robust_loss: Literal["geman_mcclure", "bisquare"] = "geman_mcclure"
    robust_sigma_px: float = Field(100.0, gt=0, description="robust-loss scale in pixels")
    bisquare_c: float = Field(4.6851, gt=0, description="Tukey bisquare tuning constant, in units of the scale")
    weight_data: float = Field(0.001, ge=0)
    weight_pose: float = Field(0.04, ge=0, description="L2 prior on per-bone rotations")
    weight_joint_limits: float = Field(1.0, ge=0, description="penalty past anatomical joint ranges")
    weight_shape: float = Field(0.05, ge=0, description="L2 prior of the phenotype towards its start")
    weight_smooth: float = Field(5.0, ge=0, description="joint smoothness over consecutive frames, per m^2")
    weight_smooth_stage2: float | None = Field(None, ge=0, description="stage 2's smoothness weight when it differs")
    optimise_camera_scale: bool = Field(False, description="stage 2 also scales the focal length (the paper's camera scale)")
    init_age_years: float = Field(6.0, ge=0, le=90, description="age the phenotype starts from without a roster (a child)")
    min_keypoint_confidence: float = Field(0.3, ge=0, le=1, description="keypoints below count as missing")
    min_visible_keypoints: int = Field(6, ge=1, description="frames with fewer usable keypoints are interpolated")
    # Scale cues (used only when the run provides them).
    weight_age_prior: float = Field(1.0, ge=0, description="roster age prior, per (SD of age)^2")
    age_prior_sd_years: float = Field(0.5, gt=0)
    weight_height_prior: float = Field(1.0, ge=0, description="height prior (roster or WHO), per (SD)^2")
    measured_height_sd_m: float = Field(0.01, gt=0, description="uncertainty of a measured height")
    weight_floor_contact: float = Field(1.0, ge=0, description="lowest foot point on the floor, robust")
    weight_floor_penetration: float = Field(10.0, ge=0, description="no keypoint below the floor")
    floor_contact_scale_m: float = Field(0.03, gt=0, description="robust scale of the contact term")
    keypoints_only_height_rel_sd: float = Field(
        0.15, gt=0, description="relative height SD reported without a scale cue (size-distance ambiguity)"
    )
    # Long videos.
    window_frames: int = Field(600, ge=0, description="fit poses in windows of this many frames (0: whole track at once)")
    window_overlap: int = Field(16, ge=0, description="frames shared by consecutive windows, blended")
    shape_frames: int = Field(48, ge=1, description="frames, spread over the track, that fit the shared shape")
