"""The body model and pose prior a pipeline's fit config names, built in one place.

The fit, the render and the audit all rebuild the fitted meshes; they build the body here so
that all three use the very model (and files) the fit used.
"""

from __future__ import annotations

import torch

from anonymizer.body.interface import BodyModel
from anonymizer.body.registry import load_body_model
from anonymizer.fit.config import FitConfig
from anonymizer.fit.priors import L2LimitsPrior, PosePrior, VPoserPrior


def build_body(config: FitConfig, dtype: torch.dtype = torch.float32) -> BodyModel:
    """The body model of ``config`` on ``config.device``.

    Raises:
        ConfigError: the model and its files do not match.
        ModelFileError: a user-supplied model file is missing or malformed.
    """
    return load_body_model(
        config.body_model,
        model_path=config.model_path,
        kid_template_path=config.kid_template_path,
        device=config.device,
        dtype=dtype,
    )


def build_pose_prior(config: FitConfig, body: BodyModel) -> PosePrior:
    """The pose prior of ``config`` for ``body`` (VPoser read once per process and file)."""
    if config.pose_prior == "vposer":
        from anonymizer.fit.vposer import load_vposer

        assert config.vposer_path is not None  # FitConfig's validator requires it
        vposer = load_vposer(config.vposer_path, device=str(body.device), dtype=body.dtype)
        return VPoserPrior(vposer, body.pose_bones, weight_pose=config.weight_pose, weight_limits=config.weight_joint_limits)
    return L2LimitsPrior(
        body.pose_bones, weight_pose=config.weight_pose, weight_limits=config.weight_joint_limits,
        modes=config.pose_prior_modes, scale_rad=config.pose_prior_scale_rad,
    )  # fmt: skip
