"""Training the estimator: the one command that regenerates the data and the shipped weights.

    .venv/bin/python -m anonymizer.estimate.train --out anonymizer/estimate/data

generates the synthetic set (:mod:`anonymizer.estimate.synthetic`), trains on it with fresh
detector-like noise every batch (:mod:`anonymizer.estimate.augment`), calibrates the predicted
uncertainty on held-out subjects, measures per age group, and writes ``aionhmr-b-kp.safetensors``
with its sidecar ``aionhmr-b-kp.json`` (digest, calibration, configuration, metrics). Seeded and
on the CPU: the same configuration on the same machine gives the same bytes. The same loop
fine-tunes on a steward's own fits (:mod:`anonymizer.fit.finetune`).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import logging
import math
import sys
import time
from importlib import resources
from pathlib import Path
from typing import Callable

import numpy as np
import torch
from pydantic import BaseModel, ConfigDict, Field

from anonymizer.core.sealing import sealed, write_text_sealed
from anonymizer.estimate.augment import corrupt
from anonymizer.estimate.detector_map import DetectorMap, DetectorResiduals, load_shipped_map, load_shipped_residuals
from anonymizer.estimate.features import normalise
from anonymizer.estimate.network import SHAPE_TARGETS, EstimatorNet, rotmat_to_orient6d
from anonymizer.estimate.synthetic import SyntheticSet, generate

logger = logging.getLogger(__name__)

WEIGHTS_NAME = "aionhmr-b-kp"
FORMAT_VERSION = 1
# The sources whose code decides the weights: a change to any of them calls for retraining.
TRAINING_SOURCES = ("augment.py", "detector_map.py", "features.py", "network.py", "synthetic.py", "train.py", "data/detector-map-mediapipe.json", "data/detector-residuals-mediapipe.npz")
# Age groups the metrics are reported in, by upper age in years.
AGE_GROUPS = (("infant", 1.5), ("toddler", 4.0), ("child", 13.0), ("teen", 18.0), ("adult", 200.0))


class TrainConfig(BaseModel):
    """Everything that decides the trained weights."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    seed: int = 0
    subjects: int = Field(16000, ge=8, description="synthetic training subjects")
    windows_per_subject: int = Field(3, ge=1)
    frames: int = Field(4, ge=1, description="frames per training window")
    val_subjects: int = Field(600, ge=8, description="held-out subjects for calibration and metrics")
    epochs: int = Field(80, ge=1)
    batch: int = Field(256, ge=8)
    learning_rate: float = Field(2e-3, gt=0)
    hidden: int = Field(256, ge=8)
    min_confidence: float = Field(0.3, ge=0, le=1, description="the fit's keypoint confidence floor")
    weight_orient: float = 0.5
    weight_pose: float = 0.1
    detector_map: bool = Field(True, description="move anny's keypoints to where the default detector marks them (the shipped map)")
    detector_residuals: bool = Field(True, description="give mapped windows the default detector's own errors on rendered subjects")


def training_code_digest() -> str:
    """SHA-256 over the sources that decide the weights (names and bytes, in order)."""
    digest = hashlib.sha256()
    package = resources.files("anonymizer.estimate")
    for name in TRAINING_SOURCES:
        digest.update(name.encode() + b"\0" + package.joinpath(name).read_bytes() + b"\0")
    return digest.hexdigest()


def shape_targets(phenotype: np.ndarray, height_m: np.ndarray) -> np.ndarray:
    """(N, 6) targets in SHAPE_TARGETS order from (N, 6) anny phenotypes and (N,) heights."""
    from anonymizer.body.anny_model import PHENOTYPE_LABELS

    columns = [phenotype[:, PHENOTYPE_LABELS.index("age")], np.log(height_m)]
    columns += [phenotype[:, PHENOTYPE_LABELS.index(n)] for n in ("gender", "muscle", "weight", "proportions")]
    return np.stack(columns, axis=1).astype(np.float32)


class Windows:
    """Training windows: inputs (clean 3D to corrupt, or observed 2D as they are) and targets."""

    def __init__(
        self, targets: np.ndarray, orient: np.ndarray, pose: np.ndarray, *, keypoints3d=None, focal=None, keypoints2d=None, mask=None, detector_map: DetectorMap | None = None,
        residuals: DetectorResiduals | None = None, posture=None,
    ):  # fmt: skip
        self.targets = torch.as_tensor(targets)
        self.orient6d = rotmat_to_orient6d(_rotmats(torch.as_tensor(orient)))
        self.pose = torch.as_tensor(pose)
        self.keypoints3d = None if keypoints3d is None else torch.as_tensor(keypoints3d)
        self.focal = None if focal is None else torch.as_tensor(focal)
        self.keypoints2d = None if keypoints2d is None else torch.as_tensor(keypoints2d)
        self.mask = None if mask is None else torch.as_tensor(mask)
        self.detector_map = detector_map
        self.residuals = residuals
        self.posture = None if posture is None else torch.as_tensor(np.asarray(posture, dtype=np.int64))

    @classmethod
    def synthetic(cls, data: SyntheticSet, detector_map: DetectorMap | None = None, residuals: DetectorResiduals | None = None) -> "Windows":
        targets = shape_targets(data.phenotype, data.height_m)
        return cls(
            targets, data.global_orient, data.body_pose, keypoints3d=data.keypoints3d, focal=data.focal, detector_map=detector_map, residuals=residuals, posture=data.posture
        )

    def __len__(self) -> int:
        return len(self.targets)

    def inputs(self, index: torch.Tensor, generator: torch.Generator, min_confidence: float) -> tuple[torch.Tensor, torch.Tensor]:
        """(features (B, T, F), mask (B, T)) of the windows at ``index``."""
        if self.keypoints3d is not None:
            posture = None if self.posture is None else self.posture[index]
            points, mask = corrupt(self.keypoints3d[index], self.focal[index], generator, detector_map=self.detector_map, residuals=self.residuals, posture=posture)
        else:
            points, mask = self.keypoints2d[index], self.mask[index]
        return normalise(points, min_confidence), mask


def _rotmats(rotvec: torch.Tensor) -> torch.Tensor:
    from anonymizer.body.kernels import rotvec_to_rotmat

    return rotvec_to_rotmat(rotvec.double()).float()


def losses(out: dict[str, torch.Tensor], windows: Windows, index: torch.Tensor, mask: torch.Tensor, stats: dict, config: TrainConfig) -> dict[str, torch.Tensor]:
    """Squared error of the shape targets' means and Gaussian NLL of their variances (the mean
    detached there: an NLL alone scales the mean's gradient by 1/variance, and a network that
    starts unsure then barely learns the mean), squared error of orientation and pose on valid
    frames."""
    y = (windows.targets[index] - stats["mean"]) / stats["std"]
    mean, logvar = out["shape_mean"], out["shape_logvar"]
    nll = 0.5 * (y - mean) ** 2 + 0.5 * (logvar + (y - mean.detach()) ** 2 * torch.exp(-logvar))
    frames = mask.to(y.dtype)
    n = frames.sum().clamp(min=1.0)
    orient = (((out["orient6d"] - windows.orient6d[index]) ** 2).sum(-1) * frames).sum() / n
    pose = (((out["body_pose"] - windows.pose[index]) ** 2).sum((-1, -2)) * frames).sum() / n / out["body_pose"].shape[-2]
    total = nll.sum(-1).mean() + config.weight_orient * orient + config.weight_pose * pose
    return {"total": total, "nll": nll.sum(-1).mean(), "orient": orient, "pose": pose}


def fit_network(
    net: EstimatorNet,
    windows: Windows,
    stats: dict,
    config: TrainConfig,
    *,
    epochs: int,
    learning_rate: float,
    progress: Callable[[int, int, float], None] | None = None,
) -> None:
    """Adam with cosine decay over ``epochs`` passes, in a seeded order with seeded noise."""
    generator = torch.Generator().manual_seed(config.seed + 1)
    optimiser = torch.optim.Adam(net.parameters(), lr=learning_rate)
    steps_per_epoch = max(1, math.ceil(len(windows) / config.batch))
    total = epochs * steps_per_epoch
    schedule = torch.optim.lr_scheduler.LambdaLR(optimiser, lambda s: 0.5 * (1 + math.cos(math.pi * min(s, total) / total)))
    net.train()
    step = 0
    for epoch in range(epochs):
        order = torch.randperm(len(windows), generator=generator)
        running = 0.0
        for k in range(steps_per_epoch):
            index = order[k * config.batch : (k + 1) * config.batch]
            features, mask = windows.inputs(index, generator, config.min_confidence)
            loss = losses(net(features, mask), windows, index, mask, stats, config)["total"]
            optimiser.zero_grad()
            loss.backward()
            torch.nn.utils.clip_grad_norm_(net.parameters(), 5.0)
            optimiser.step()
            schedule.step()
            running += float(loss.detach())
            step += 1
        if progress is not None:
            progress(epoch + 1, epochs, running / steps_per_epoch)
    net.eval()


@torch.no_grad()
def predict(net: EstimatorNet, windows: Windows, stats: dict, config: TrainConfig, seed: int) -> dict[str, np.ndarray]:
    """Predicted target means and SDs (target units, uncalibrated) over every window."""
    generator = torch.Generator().manual_seed(seed)
    means, sds = [], []
    for start in range(0, len(windows), 1024):
        index = torch.arange(start, min(start + 1024, len(windows)))
        features, mask = windows.inputs(index, generator, config.min_confidence)
        out = net(features, mask)
        means.append(out["shape_mean"] * stats["std"] + stats["mean"])
        sds.append(torch.exp(0.5 * out["shape_logvar"]) * stats["std"])
    return {"mean": torch.cat(means).numpy(), "sd": torch.cat(sds).numpy()}


def calibration(prediction: dict[str, np.ndarray], targets: np.ndarray) -> list[float]:
    """Per target, the factor that makes the predicted SD cover the held-out error: the RMS z."""
    z = (targets - prediction["mean"]) / prediction["sd"]
    return [float(max(1.0, math.sqrt(float(np.mean(z[:, k] ** 2))))) for k in range(z.shape[1])]


def group_metrics(prediction: dict[str, np.ndarray], targets: np.ndarray, calib: list[float]) -> dict[str, dict[str, float]]:
    """Per age group: mean, SD and worst |height error| %, age MAE (years), and the share of
    subjects within +-2 calibrated SD of their true height."""
    from anonymizer.body.anny_model import age_param_to_years

    true_h = np.exp(targets[:, 1])
    pred_h = np.exp(prediction["mean"][:, 1])
    rel = np.abs(pred_h - true_h) / true_h * 100
    inside = np.abs(targets[:, 1] - prediction["mean"][:, 1]) <= 2 * calib[1] * prediction["sd"][:, 1]
    years = age_param_to_years(torch.as_tensor(targets[:, 0], dtype=torch.float64)).numpy()
    pred_years = age_param_to_years(torch.as_tensor(prediction["mean"][:, 0], dtype=torch.float64).clamp(0, 1)).numpy()
    out = {}
    lower = 0.0
    for name, upper in AGE_GROUPS:
        sel = (years >= lower) & (years < upper)
        lower = upper
        if not sel.any():
            continue
        out[name] = {
            "subjects": int(sel.sum()),
            "height_abs_err_pct": round(float(rel[sel].mean()), 2),
            "height_abs_err_pct_sd": round(float(rel[sel].std()), 2),
            "height_abs_err_pct_worst": round(float(rel[sel].max()), 2),
            "age_mae_years": round(float(np.abs(pred_years[sel] - years[sel]).mean()), 2),
            "height_within_2sd": round(float(inside[sel].mean()), 3),
        }
    return out


def target_stats(targets: np.ndarray) -> dict[str, torch.Tensor]:
    return {"mean": torch.as_tensor(targets.mean(0)), "std": torch.as_tensor(targets.std(0) + 1e-3)}


def _generated(config: TrainConfig, cache: Path | None, split: str, make: Callable[[], SyntheticSet]) -> SyntheticSet:
    """A synthetic split, read from ``cache`` when it holds this configuration's (the data
    depend on the generator's source, the seed and the sizes, not on the training settings)."""
    if cache is None:
        return make()
    # The data are what the generator and the body model make of the seed.
    source = resources.files("anonymizer.estimate").joinpath("synthetic.py").read_bytes()
    source += b"".join(resources.files("anonymizer.body").joinpath(n).read_bytes() for n in ("anny_model.py", "kernels.py"))
    sizes = f"{split}/{config.seed}/{config.subjects}/{config.val_subjects}/{config.windows_per_subject}/{config.frames}"
    key = hashlib.sha256(source + sizes.encode()).hexdigest()[:16]
    path = cache / f"synthetic-{split}-{key}.npz"
    if path.is_file():
        with np.load(path, allow_pickle=False) as data:
            return SyntheticSet(**{k: data[k] for k in data.files})
    result = make()
    # An open file, not the staging name: np.savez would add ".npz" to a name without it.
    with sealed(path, unique=True) as staging, open(staging, "wb") as out:
        np.savez(out, **result.arrays())
    return result


def train(
    config: TrainConfig,
    progress: Callable[[str, int, int], None] | None = None,
    cache: Path | None = None,
    detector_map: DetectorMap | None = None,
    residuals: DetectorResiduals | None = None,
) -> tuple[EstimatorNet, dict]:
    """Generate (or read from ``cache``), train, calibrate and measure; returns the network and
    its metadata. ``detector_map`` and ``residuals`` replace the shipped ones (with
    ``config.detector_map`` and ``config.detector_residuals``)."""
    torch.manual_seed(config.seed)
    started = time.perf_counter()
    report = progress or (lambda stage, done, total: None)
    done = {"n": 0}

    def generated(n: int) -> None:
        done["n"] += n
        report("generating synthetic subjects", done["n"], config.subjects + config.val_subjects)

    train_set = _generated(config, cache, "train", lambda: generate(
        config.subjects, windows_per_subject=config.windows_per_subject, frames=config.frames, seed=config.seed, progress=generated))
    val_set = _generated(config, cache, "val", lambda: generate(
        config.val_subjects, windows_per_subject=1, frames=config.frames, seed=config.seed + 10_000, progress=generated))
    if not config.detector_map:
        detector_map = None
    elif detector_map is None:
        detector_map = load_shipped_map()
    if detector_map is None or not config.detector_residuals:
        residuals = None
    elif residuals is None:
        residuals = load_shipped_residuals()
    windows = Windows.synthetic(train_set, detector_map, residuals)
    val = Windows.synthetic(val_set, detector_map, residuals)
    stats = target_stats(windows.targets.numpy())
    net = EstimatorNet(config.hidden)
    fit_network(net, windows, stats, config, epochs=config.epochs, learning_rate=config.learning_rate,
                progress=lambda e, n, loss: report(f"training (loss {loss:.3f})", e, n))  # fmt: skip
    prediction = predict(net, val, stats, config, seed=config.seed + 20_000)
    calib = calibration(prediction, val.targets.numpy())
    meta = {
        "format_version": FORMAT_VERSION,
        "name": WEIGHTS_NAME,
        "hidden": config.hidden,
        "shape_targets": list(SHAPE_TARGETS),
        "target_mean": stats["mean"].tolist(),
        "target_std": stats["std"].tolist(),
        "sd_calibration": calib,
        "min_confidence": config.min_confidence,
        "train_config": config.model_dump(mode="json"),
        "training_code_sha256": training_code_digest(),
        "detector_map": None if detector_map is None else {k: detector_map.meta.get(k) for k in ("detector", "frames", "frames_found", "held_out_rms_identity_mean", "held_out_rms_mapped_mean")},
        "detector_residual_frames": None if residuals is None else len(residuals.posture),
        "metrics_synthetic_val": group_metrics(prediction, val.targets.numpy(), calib),
        "train_seconds": round(time.perf_counter() - started, 1),
    }
    return net, meta


def save(net: EstimatorNet, meta: dict, folder: Path, name: str = WEIGHTS_NAME) -> Path:
    """Write ``<name>.safetensors`` and the sidecar ``<name>.json`` (with the weights' SHA-256)."""
    from safetensors.torch import save_file

    weights = folder / f"{name}.safetensors"
    with sealed(weights) as staging:
        save_file({k: v.detach().float().contiguous() for k, v in sorted(net.state_dict().items())}, str(staging))
    sidecar = dict(meta, weights_sha256=hashlib.sha256(weights.read_bytes()).hexdigest())
    sidecar.pop("train_seconds", None)  # wall-clock time would make two identical runs differ
    write_text_sealed(folder / f"{name}.json", json.dumps(sidecar, indent=2, sort_keys=True) + "\n")
    return weights


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m anonymizer.estimate.train", description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, required=True, help="folder for aionhmr-b-kp.safetensors and .json")
    parser.add_argument("--subjects", type=int, default=TrainConfig().subjects)
    parser.add_argument("--val-subjects", type=int, default=TrainConfig().val_subjects)
    parser.add_argument("--epochs", type=int, default=TrainConfig().epochs)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=1, help="torch threads (one avoids spinning on a shared machine)")
    parser.add_argument("--cache", type=Path, default=None, help="keep the generated synthetic data here and reuse it")
    parser.add_argument("--detector-map", type=Path, default=None, help="the detector map to train with (default: the shipped one)")
    parser.add_argument("--detector-residuals", type=Path, default=None, help="the detector residuals to train with (default: the shipped ones)")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s", stream=sys.stderr)
    torch.set_num_threads(args.threads)
    config = TrainConfig(subjects=args.subjects, val_subjects=args.val_subjects, epochs=args.epochs, seed=args.seed)
    last = {"stage": None, "t": 0.0}

    def progress(stage: str, done: int, total: int) -> None:
        # Plain lines at most every 5 s (and at each stage's end): a terminal and a log alike.
        now = time.perf_counter()
        if stage != last["stage"] or done == total or now - last["t"] > 5:
            logger.info("%s: %d/%d", stage, done, total)
            last["stage"], last["t"] = stage, now

    detector_map = DetectorMap.load(args.detector_map) if args.detector_map else None
    residuals = DetectorResiduals.load(args.detector_residuals) if args.detector_residuals else None
    net, meta = train(config, progress, cache=args.cache, detector_map=detector_map, residuals=residuals)
    path = save(net, meta, args.out)
    from anonymizer.estimate.card import write_card

    write_card(json.loads(path.with_suffix(".json").read_text(encoding="utf-8")), args.out)
    logger.info("wrote %s and its model card (%.0f s)", path, meta["train_seconds"])
    print(json.dumps({"weights": str(path), "train_seconds": meta["train_seconds"], "metrics": meta["metrics_synthetic_val"]}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
