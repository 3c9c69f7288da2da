"""Loading the estimator's weights and estimating one person's size, age, orientation and pose.

The shipped weights (``data/aionhmr-b-kp.safetensors``, made by :mod:`anonymizer.estimate.train`)
load by default; a steward's fine-tuned weights load from a path. safetensors holds tensors only
(nothing in the file is run); the sidecar JSON holds the weights' SHA-256, the target scaling and
the uncertainty calibration, and a file that does not match it, or whose tensors do not match
the network, is refused with a :class:`~anonymizer.core.errors.ModelFileError`.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import math
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import numpy as np
import torch

from anonymizer.core.errors import ModelFileError
from anonymizer.estimate.features import normalise
from anonymizer.estimate.network import SHAPE_TARGETS, EstimatorNet, orient6d_to_rotmat

FORMAT_VERSION = 1
WINDOW = 4  # frames per window, as trained
# How alike the errors of one person's windows are (the same body, camera and detector): W
# windows count as W / (1 + (W - 1) * this), at most 1.7 independent readings. Measured on 40-frame
# synthetic tracks through the detector map and real residuals (two seeds of 160): 0.25 cut
# adults' height error from 16 to 11 % but its 2 SD covered only 88-89 % of the subjects; 0.6 cuts
# it to 13-13.5 % and covers 93-96 % (the windows averaged: 97-98 %); children's error unchanged.
WINDOW_CORRELATION = 0.6
# Where a proposed role turns adult (RolesConfig.adult_min_age_years' default): proportions stop
# changing in the mid-teens, so 16 is also where the estimator can still tell.
ADULT_YEARS = 16.0
_PHENO_FROM_TARGET = {"gender": 2, "muscle": 3, "weight": 4, "proportions": 5}


@dataclass(frozen=True)
class SizeAgeEstimate:
    """What the estimator says of one person (calibrated SDs; camera-frame orientation)."""

    age_years: float
    age_sd_years: float
    age_param: float  # anny's age parameter, and its SD
    age_param_sd: float
    height_m: float
    height_sd_m: float
    phenotype: dict[str, float]  # anny's gender, muscle, weight, proportions
    adult_probability: float  # P(age >= ADULT_YEARS) under the estimate
    global_orient: np.ndarray  # (T, 3) axis-angle per input frame, camera frame
    body_pose: np.ndarray  # (T, 16, 3) axis-angle per input frame, anny's POSE_BONES

    def take(self, index) -> "SizeAgeEstimate":
        """The same estimate with its per-frame orientation and pose at ``index`` only."""
        return dataclasses.replace(self, global_orient=self.global_orient[index], body_pose=self.body_pose[index])


def shipped_weights() -> Path:
    """Path of the weights that ship in the package."""
    return Path(str(resources.files("anonymizer.estimate").joinpath("data/aionhmr-b-kp.safetensors")))


class KeypointEstimator:
    """AionHMR-b-kp: 2D keypoints (one frame or a window) to anny's phenotype with SDs, plus
    orientation and pose to start a fit. Runs on the CPU in a millisecond or two per person."""

    def __init__(self, net: EstimatorNet, meta: dict, path: Path):
        self.net = net.eval()
        self.meta = meta
        self.path = path
        self._mean = torch.tensor(meta["target_mean"], dtype=torch.float32)
        self._std = torch.tensor(meta["target_std"], dtype=torch.float32)
        self._calibration = torch.tensor(meta["sd_calibration"], dtype=torch.float32)
        self.min_confidence = float(meta["min_confidence"])

    @property
    def target_scaling(self) -> dict[str, torch.Tensor]:
        """The (6,) ``mean`` and ``std`` that standardise the shape targets, as training used them."""
        return {"mean": self._mean, "std": self._std}

    @classmethod
    def load(cls, path: str | Path | None = None) -> "KeypointEstimator":
        """Load weights (default: the shipped ones) and their sidecar ``.json`` beside them.

        Raises:
            ModelFileError: missing, malformed, or not matching its sidecar's digest or the network.
        """
        weights = (Path(path) if path is not None else shipped_weights()).resolve()
        try:
            status = weights.stat()
        except OSError as exc:
            raise ModelFileError(weights, f"cannot be read ({exc.strerror or exc})") from exc
        # Cached per file state: a replaced file is read again.
        return _load(weights, status.st_size, status.st_mtime_ns)

    @torch.inference_mode()
    def estimate(self, keypoints: np.ndarray) -> SizeAgeEstimate:
        """Estimate from (T, 23, 3) keypoints (x px, y px, confidence) of one person's frames.

        Frames are read in windows of four consecutive frames; the shape of each window is one
        reading, and the readings are pooled by :func:`pool_windows`: the evidence of each
        window adds up, as far as windows of one person are independent readings.
        """
        out = self.readings(keypoints)
        t = len(keypoints)
        # Pooled in the standardised units the network was trained in, where the training
        # population is N(0, 1) per target; the calibration widens each window's reading first.
        mean, variance = pool_windows(out["shape_mean"], out["shape_variance"])
        orient = orient6d_to_rotmat(out["orient6d"]).reshape(-1, 3, 3)[: t]
        pose = out["body_pose"].reshape(-1, 16, 3)[: t]
        return self.to_estimate(mean, variance, orient, pose)

    @torch.inference_mode()
    def readings(self, keypoints: np.ndarray) -> dict[str, torch.Tensor]:
        """The network's output on (T, 23, 3) keypoints in windows of WINDOW frames (the last
        one padded): per window ``shape_mean`` and calibrated ``shape_variance`` (W, 6),
        standardised, and per frame of the windows ``orient6d`` and ``body_pose``."""
        points = torch.as_tensor(np.asarray(keypoints, dtype=np.float32))
        if points.ndim != 3 or points.shape[1:] != (23, 3):
            raise ValueError(f"keypoints must be (T, 23, 3), not {tuple(points.shape)}")
        t = points.shape[0]
        n_windows = math.ceil(t / WINDOW)
        index = torch.arange(n_windows * WINDOW).clamp(max=t - 1).reshape(n_windows, WINDOW)
        mask = (torch.arange(n_windows * WINDOW) < t).reshape(n_windows, WINDOW)
        out = self.net(normalise(points[index], self.min_confidence), mask)
        out["shape_variance"] = torch.exp(out.pop("shape_logvar")) * self._calibration**2
        return out

    def to_estimate(self, mean: torch.Tensor, variance: torch.Tensor, orient: torch.Tensor, pose: torch.Tensor) -> SizeAgeEstimate:
        """The estimate of a standardised (6,) shape reading and its variance, (T, 3, 3)
        orientations and (T, 16, 3) poses."""
        return _to_estimate(mean * self._std + self._mean, variance.sqrt() * self._std, orient, pose)


def mix_windows(means: torch.Tensor, variances: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(W, K) window readings pooled as a mixture: the mean of the means, and the mean variance
    plus the means' spread. No evidence adds up: many windows read as uncertain as one."""
    mean = means.mean(0)
    return mean, variances.mean(0) + ((means - mean) ** 2).mean(0)


def pool_windows(means: torch.Tensor, variances: torch.Tensor, correlation: float = WINDOW_CORRELATION) -> tuple[torch.Tensor, torch.Tensor]:
    """One reading of a person's shape from the readings of its windows.

    Each window's reading is a posterior: the training population's prior, N(0, 1) per target in
    standardised units, times what the window showed. Multiplying the windows' posteriors and
    dividing the prior out all but once adds their evidence up, so a long track of an adult,
    each window of which the prior pulls towards childhood, reads more adult than any one window
    (the mean of the windows' means would keep each one's pull). Windows of one person are not
    independent (one body, one camera, a detector that errs alike on them), so ``W`` windows
    count as ``W / (1 + (W - 1) * correlation)``: at most ``1 / correlation``. Where the windows
    carry no evidence beyond the prior (a posterior wider than the population, as the age of a
    truncated body can be), the readings are pooled as a mixture instead: the mean of the means
    and their mean variance plus their spread. Pooled, the spread of the windows' means beyond
    what their own variances explain widens the result, so windows that disagree do not give a
    confident answer.

    Args:
        means: (W, K) the windows' means, standardised.
        variances: (W, K) their (calibrated) variances, standardised.
        correlation: the windows' error correlation.
    Returns:
        ((K,) mean, (K,) variance), standardised. One window gives back its own reading.
    """
    w = means.shape[0]
    precision = 1.0 / variances
    mean_precision = precision.mean(0)
    effective = w / (1.0 + (w - 1) * correlation)
    pooled_precision = effective * (mean_precision - 1.0) + 1.0
    pooled_mean = effective * (precision * means).mean(0) / pooled_precision
    mixture_mean, mixture_variance = mix_windows(means, variances)
    spread = mixture_variance - variances.mean(0)
    evidence = mean_precision > 1.0
    mean = torch.where(evidence, pooled_mean, mixture_mean)
    excess = (spread - variances.mean(0)).clamp(min=0.0)
    variance = torch.where(evidence, 1.0 / pooled_precision.clamp(min=1.0) + excess, mixture_variance)
    return mean, variance


def _rotvecs(rotmat: torch.Tensor) -> np.ndarray:
    """(T, 3) axis-angle of (T, 3, 3) rotations: the log map, scipy's only near a half turn."""
    r = rotmat.double()
    cos = ((r[:, 0, 0] + r[:, 1, 1] + r[:, 2, 2] - 1) / 2).clamp(-1.0, 1.0)
    theta = torch.arccos(cos)
    axis = torch.stack([r[:, 2, 1] - r[:, 1, 2], r[:, 0, 2] - r[:, 2, 0], r[:, 1, 0] - r[:, 0, 1]], -1)
    scale = torch.where(theta < 1e-6, torch.full_like(theta, 0.5), theta / (2 * torch.sin(theta).clamp(min=1e-12)))
    out = (axis * scale[:, None]).numpy()
    near_half_turn = (theta > math.pi - 1e-3).numpy()
    if near_half_turn.any():
        from scipy.spatial.transform import Rotation

        out[near_half_turn] = Rotation.from_matrix(r[near_half_turn].numpy()).as_rotvec()
    return out


@functools.lru_cache(maxsize=1)
def _adult_age_param() -> float:
    from anonymizer.body.anny_model import years_to_age_param

    return float(years_to_age_param(torch.tensor(ADULT_YEARS, dtype=torch.float64)))


def _to_estimate(mean: torch.Tensor, sd: torch.Tensor, orient: torch.Tensor, pose: torch.Tensor) -> SizeAgeEstimate:
    from anonymizer.body.anny_model import AGE_PARAM_ANCHORS, AGE_YEARS_ANCHORS

    age_param = float(mean[0].clamp(0.0, 1.0))
    age_sd = float(sd[0])

    def years(a: float) -> float:
        # anny's own piecewise-linear age scale, in plain numpy: this runs per person.
        return float(np.interp(min(max(a, 0.0), 1.0), AGE_PARAM_ANCHORS, AGE_YEARS_ANCHORS))

    # The SD in years: half the span of +-1 SD in the age parameter, mapped through anny's
    # piecewise-linear age scale (wide in adulthood, where proportions no longer change).
    age_sd_years = (years(age_param + age_sd) - years(age_param - age_sd)) / 2
    adult = 0.5 * (1 + math.erf((age_param - _adult_age_param()) / (max(age_sd, 1e-6) * math.sqrt(2))))
    log_h, log_h_sd = float(mean[1]), float(sd[1])
    height = math.exp(log_h)
    return SizeAgeEstimate(
        age_years=years(age_param),
        age_sd_years=age_sd_years,
        age_param=age_param,
        age_param_sd=age_sd,
        height_m=height,
        height_sd_m=height * log_h_sd,
        phenotype={name: float(mean[k].clamp(0.0, 1.0)) for name, k in _PHENO_FROM_TARGET.items()},
        adult_probability=adult,
        global_orient=_rotvecs(orient),
        body_pose=pose.double().numpy(),
    )


@functools.lru_cache(maxsize=4)
def _load(weights: Path, size: int, mtime_ns: int) -> KeypointEstimator:
    sidecar = weights.with_suffix(".json")
    try:
        blob = weights.read_bytes()
    except OSError as exc:
        raise ModelFileError(weights, f"cannot be read ({exc.strerror or exc})") from exc
    try:
        meta = json.loads(sidecar.read_text(encoding="utf-8"))
    except OSError as exc:
        raise ModelFileError(sidecar, f"the estimator's sidecar cannot be read ({exc.strerror or exc})") from exc
    except ValueError as exc:
        raise ModelFileError(sidecar, f"the estimator's sidecar is not JSON ({exc})") from exc
    problems = _check_meta(meta)
    if problems:
        raise ModelFileError(sidecar, "; ".join(problems))
    if hashlib.sha256(blob).hexdigest() != meta["weights_sha256"]:
        raise ModelFileError(weights, "does not match the SHA-256 in its sidecar (damaged or tampered with)")
    from safetensors import SafetensorError
    from safetensors.torch import load as load_tensors

    try:
        tensors = load_tensors(blob)
    except (SafetensorError, ValueError, RuntimeError) as exc:
        raise ModelFileError(weights, f"is not a valid safetensors file ({exc})") from exc
    net = EstimatorNet(int(meta["hidden"]))
    expected = net.state_dict()
    if set(tensors) != set(expected):
        missing, extra = sorted(set(expected) - set(tensors)), sorted(set(tensors) - set(expected))
        raise ModelFileError(weights, f"tensors do not match the network (missing {missing[:3]}, unexpected {extra[:3]})")
    for name, tensor in tensors.items():
        if tensor.shape != expected[name].shape or tensor.dtype != torch.float32:
            raise ModelFileError(weights, f"tensor {name} is {tuple(tensor.shape)} {tensor.dtype}, expected {tuple(expected[name].shape)} float32")
        if not torch.isfinite(tensor).all():
            raise ModelFileError(weights, f"tensor {name} holds NaN or infinity")
    net.load_state_dict(tensors)
    return KeypointEstimator(net, meta, weights)


def _check_meta(meta) -> list[str]:
    if not isinstance(meta, dict):
        return ["the sidecar is not a JSON object"]
    problems = []
    if meta.get("format_version") != FORMAT_VERSION:
        problems.append(f"format_version {meta.get('format_version')!r}, this code reads {FORMAT_VERSION}")
    if not isinstance(meta.get("weights_sha256"), str) or len(meta["weights_sha256"]) != 64:
        problems.append("weights_sha256 missing")
    if meta.get("shape_targets") != list(SHAPE_TARGETS):
        problems.append(f"shape_targets {meta.get('shape_targets')!r}, expected {list(SHAPE_TARGETS)}")
    if not isinstance(meta.get("hidden"), int) or meta["hidden"] < 1:
        problems.append("hidden (network width) missing")
    for key in ("target_mean", "target_std", "sd_calibration"):
        values = meta.get(key)
        if not (isinstance(values, list) and len(values) == len(SHAPE_TARGETS) and all(isinstance(v, (int, float)) and math.isfinite(v) for v in values)):
            problems.append(f"{key} must be {len(SHAPE_TARGETS)} finite numbers")
        elif key != "target_mean" and min(values) <= 0:
            problems.append(f"{key} must be positive")
    if not isinstance(meta.get("min_confidence"), (int, float)) or not 0 <= meta["min_confidence"] <= 1:
        problems.append("min_confidence must be in [0, 1]")
    return problems
