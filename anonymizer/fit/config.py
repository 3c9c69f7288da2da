"""Configuration of the fit stage (AionHMR-a on the anny or the SMPL-A body model)."""

from __future__ import annotations

import functools
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, computed_field, model_validator

from anonymizer.core.errors import ConfigError, ModelFileError
from anonymizer.core.hashing import sha256_file


PosePriorName = Literal["l2_limits", "vposer"]

# The pose prior's weight where a config gives none (weight_pose's default, so a dump and a stage
# key hold the weight the fit uses, not a None that means it): vposer's is the paper's weight on VPoser's
# latent; the L2 prior on rotations needs a stronger one to settle what 2D keypoints leave open
# in depth, which its nearest-centre mixture makes safe for seated, crawling and arms-raised
# poses, and its robust scale for poses between them (benchmarks/fit_accuracy.py).
POSE_WEIGHT_DEFAULTS: dict[str, float] = {"l2_limits": 0.5, "vposer": 0.04}
# Fields whose default follows another field's value.
_FOLLOWING_DEFAULTS = ("weight_pose", "weight_smooth_stage2")


class FitConfig(BaseModel):
    """Two-stage L-BFGS fit of a body model to tracked 2D keypoints.

    Stage 1 optimises global orientation and root translation; stage 2 adds body pose and the
    shape (one per track over the clip: anny's phenotype, SMPL-A's betas and alpha) and,
    optionally, a camera scale. The data term
    is a robust 2D reprojection loss weighted by keypoint confidence. Scale cues (a calibrated
    camera with its floor, a roster's age, sex and height) are given per run, not here.

    The user-supplied model files (``model_path``, ``kid_template_path``, ``vposer_path``) are
    machine-specific paths: they are left out of every dump of the config (so out of stage keys
    and manifests); :attr:`model_files` puts each file's SHA-256 there instead, so another file
    refits and a moved one does not. Relative paths are relative to the working directory.
    """

    model_config = ConfigDict(frozen=True, extra="forbid")

    body_model: Literal["anny", "smpl-a"] = Field(
        "anny", description="anny (embedded, the default) or smpl-a (SMPL + AGORA kid direction, user files)"
    )
    model_path: Path | None = Field(None, exclude=True, description="smpl-a: SMPL-format .pkl or .npz (user-supplied)")
    kid_template_path: Path | None = Field(None, exclude=True, description="smpl-a: AGORA kid template .npy (user-supplied)")
    pose_prior: PosePriorName = Field(
        "l2_limits", description="l2_limits: free L2 + joint limits; vposer: VPoser encoder mean (smpl-a only) + joint limits"
    )
    vposer_path: Path | None = Field(None, exclude=True, description="vposer: VPoser v2 checkpoint (.ckpt or state-dict .pt)")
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
    weight_pose: float = Field(
        default_factory=lambda fields: POSE_WEIGHT_DEFAULTS[fields["pose_prior"]],
        ge=0,
        description="pose prior: L2 on per-bone rotations towards the nearest centre (l2_limits) or squared VPoser latent "
        "mean (vposer); not given: the pose prior's own weight, "
        + ", ".join(f"{weight:g} for {prior}" for prior, weight in POSE_WEIGHT_DEFAULTS.items()),
    )
    pose_prior_modes: tuple[Literal["seated", "all_fours", "arms_raised"], ...] = Field(
        ("seated", "all_fours", "arms_raised"),
        description="l2_limits: postures besides the neutral pose that each body part's L2 may centre on instead "
        "(the nearest wins); () for one centre, the neutral pose",
    )
    pose_prior_scale_rad: float = Field(
        0.5,
        ge=0,
        description="l2_limits: each body part's squared distance to its nearest centre enters robustly at this scale "
        "(Geman-McClure: quadratic near a centre, bounded far from all); 0 for plain squares",
    )
    weight_joint_limits: float = Field(1.0, ge=0, description="penalty past anatomical joint ranges")
    weight_shape: float = Field(0.05, ge=0, description="L2 prior of the shape parameters towards their start")
    weight_smooth: float = Field(1.0, ge=0, description="joint smoothness over consecutive frames, per m^2")
    smooth_term: Literal["velocity", "relative_velocity", "acceleration"] = Field(
        "relative_velocity",
        description="smoothness penalises joint displacement between frames (velocity, the paper's), the same about "
        "the joints' centroid so the body may travel (relative_velocity), or the change of displacement (acceleration)",
    )
    weight_smooth_stage2: float = Field(
        default_factory=lambda fields: fields["weight_smooth"], ge=0, description="stage 2's smoothness weight; not given: weight_smooth"
    )
    optimise_camera_scale: bool = Field(False, description="stage 2 also scales the focal length (the paper's camera scale)")
    init_age_years: float = Field(
        6.0, ge=0, le=90, description="anny: age the phenotype starts from without a roster or estimator (a child)"
    )
    estimator: Literal["aionhmr-b-kp", "none"] = Field(
        "aionhmr-b-kp",
        description="without a roster age or height, the learned keypoint estimator (anonymizer.estimate) sets the shape's "
        "start and a height and age prior with its own SD; none: the fixed start of init_age_years",
    )
    estimator_path: Path | None = Field(
        None, exclude=True, description="fine-tuned estimator weights (.safetensors beside its .json); default: the shipped ones"
    )
    age_starts_years: tuple[float, ...] = Field(
        (0.75, 2.5, 7.0, 30.0),
        description="with an estimate and no scale cue, also start the shape at these ages (at the WHO median height, "
        "within 3 of the estimate's SDs) and keep the start that fits best by robust reprojection and priors; () for the "
        "estimator's start alone",
    )
    age_start_frames: int = Field(12, ge=1, description="frames, spread over the track, on which the age starts are compared")
    init_alpha: float = Field(1.0, description="smpl-a: kid-direction weight the shape starts from without a height cue (paper: 1)")
    start_poses: tuple[Literal["seated", "all_fours", "arms_raised"], ...] = Field(
        ("seated", "all_fours", "arms_raised"), description="start poses stage 1 also tries on frames the neutral pose fits badly"
    )
    start_pose_misfit: float = Field(
        0.05, ge=0, description="mean keypoint error after stage 1, as a fraction of the person's 2D size, above which a frame tries them"
    )
    min_keypoint_confidence: float = Field(0.3, ge=0, le=1, description="keypoints below count as missing")
    min_visible_keypoints: int = Field(6, ge=1, description="frames with fewer usable keypoints are interpolated")
    # Screening the detector's errors (anonymizer.fit.screening).
    temporal_outlier_scale: float = Field(
        0.25, ge=0, description="a keypoint this far (fraction of the person's 2D size) from where its neighbours in time "
        "put it gets no weight, less further in (Tukey); 0: no temporal test"
    )
    swap_min_gain: float = Field(
        0.05, ge=0, description="a frame's left and right are exchanged back when, exchanged, they lie at most half as far "
        "and this much nearer (fraction of the size, per point) to their temporal reference; 0: never"
    )
    reweight_rounds: int = Field(2, ge=0, description="rounds of stage 2 refitted with keypoints the body cannot explain down-weighted")
    reweight_iterations: int = Field(20, ge=1, description="L-BFGS steps of each reweighting round")
    reweight_scale: float = Field(
        0.2, gt=0, description="a keypoint this far (fraction of the person's 2D size) from the fitted body's projection gets no weight"
    )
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

    @model_validator(mode="before")
    @classmethod
    def _null_is_not_given(cls, data: Any) -> Any:
        # Configs (and dumps of them) from before these defaults were resolved wrote them as null.
        if isinstance(data, dict) and any(data.get(name, 0) is None for name in _FOLLOWING_DEFAULTS):
            return {k: v for k, v in data.items() if not (k in _FOLLOWING_DEFAULTS and v is None)}
        return data

    @model_validator(mode="after")
    def _files_match_models(self) -> "FitConfig":
        problems = []
        if self.body_model == "smpl-a":
            missing = [n for n in ("model_path", "kid_template_path") if getattr(self, n) is None]
            if missing:
                problems.append(f"body_model 'smpl-a' needs {' and '.join(missing)} (user-supplied SMPL files)")
        elif self.model_path is not None or self.kid_template_path is not None:
            problems.append(f"body_model {self.body_model!r} is embedded: give no model_path or kid_template_path")
        if self.pose_prior == "vposer":
            if self.body_model != "smpl-a":
                problems.append(f"pose_prior 'vposer' is a prior over SMPL body poses; body_model {self.body_model!r} needs 'l2_limits'")
            if self.vposer_path is None:
                problems.append("pose_prior 'vposer' needs vposer_path (the user's VPoser checkpoint)")
        elif self.vposer_path is not None:
            problems.append("vposer_path is given but pose_prior is not 'vposer'")
        if problems:
            # A ConfigError passes through pydantic unwrapped, so the caller sees this message.
            raise ConfigError("[fit] " + "; ".join(problems))
        for name in ("model_path", "kid_template_path", "vposer_path", "estimator_path"):
            path = getattr(self, name)
            if path is not None and not Path(path).is_file():
                raise ModelFileError(path, f"({name}) does not exist" if not Path(path).exists() else f"({name}) is not a file")
        return self

    @computed_field(description="SHA-256 of each user-supplied model file, by field name (what stage keys see of them)")
    @property
    def model_files(self) -> dict[str, str]:
        # The shipped estimator weights are package data of the fit's code, in its code version.
        return {
            name: _file_digest(Path(path).resolve(), *_stat(Path(path)))
            for name in ("model_path", "kid_template_path", "vposer_path", "estimator_path")
            if (path := getattr(self, name)) is not None
        }


def _stat(path: Path) -> tuple[int, int]:
    st = path.stat()
    return st.st_size, st.st_mtime_ns


@functools.lru_cache(maxsize=16)
def _file_digest(path: Path, size: int, mtime_ns: int) -> str:
    """SHA-256 of a model file, cached per (path, size, mtime): keys are computed per clip."""
    try:
        return sha256_file(path)
    except OSError as exc:
        raise ModelFileError(path, f"cannot be read ({exc.strerror or exc})") from exc
