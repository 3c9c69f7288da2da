"""Fine-tuning the keypoint estimator on a steward's own fits: AionHMR-b trained on AionHMR-a.

The AionHMR paper trains its fast estimator on the optimisation's pseudo ground truth. Here the
pseudo ground truth is a run's sealed fit outputs (``OUT/work/fit/<key>/``): each anny track's
fitted phenotype and height, and each frame's orientation and pose, paired with the tracked
keypoints the fit read (the fit's track input). A fit whose size came from keypoints alone says
no more about size than the estimator that started it, so by default only tracks with a scale
cue (roster age, measured height, camera and floor) teach size; ``include_keypoints_only``
takes every track.

A seeded share of the clips is held back, never trained on, and scored before and after: the
report says whether the fine-tuned weights read this archive better than the shipped ones.
The weights are trained on children's keypoints: keep them with the private material.
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from anonymizer.core.artifacts import StageStore
from anonymizer.core.errors import InputError
from anonymizer.core.records import FitFrame
from anonymizer.estimate.model import WINDOW, KeypointEstimator
from anonymizer.estimate.train import TrainConfig, Windows, calibration, fit_network, predict, save, shape_targets

logger = logging.getLogger(__name__)

REPORT_FILE = "finetune-report.json"


@dataclass
class ArchiveWindows:
    """Windows of one clip's tracks: keypoints (N, 4, 23, 3), mask (N, 4), targets and labels."""

    keypoints: list[np.ndarray] = field(default_factory=list)
    mask: list[np.ndarray] = field(default_factory=list)
    phenotype: list[np.ndarray] = field(default_factory=list)
    height: list[float] = field(default_factory=list)
    orient: list[np.ndarray] = field(default_factory=list)
    pose: list[np.ndarray] = field(default_factory=list)
    track: list[int] = field(default_factory=list)

    def __len__(self) -> int:
        return len(self.height)

    def windows(self) -> Windows:
        return Windows(
            shape_targets(np.stack(self.phenotype), np.asarray(self.height)),
            np.stack(self.orient).astype(np.float32),
            np.stack(self.pose).astype(np.float32),
            keypoints2d=np.stack(self.keypoints).astype(np.float32),
            mask=np.stack(self.mask),
        )


def collect(work_dir: Path, *, include_keypoints_only: bool = False) -> dict[str, ArchiveWindows]:
    """Per clip id, the training windows of a run's sealed anny fits."""
    from anonymizer.body.anny_model import PHENOTYPE_LABELS
    from anonymizer.fit.stage import FitOutput
    from anonymizer.track.stage import TrackOutput

    store = StageStore(work_dir)
    out: dict[str, ArchiveWindows] = {}
    fit_root = work_dir / FitOutput.stage
    for folder in sorted(p for p in fit_root.iterdir() if p.is_dir() and not p.name.endswith(".incomplete")) if fit_root.is_dir() else []:
        manifest = store.load(FitOutput.stage, folder.name)
        if manifest is None:
            continue
        track_key = next((k for k in manifest.inputs if store.load(TrackOutput.stage, k) is not None), None)
        if track_key is None:
            logger.warning("fit %s: its track output is gone; left out", folder.name)
            continue
        fit = FitOutput.open(folder)
        tracks = {t.track_id: t for t in fit.tracks() if t.body_model == "anny" and (include_keypoints_only or set(t.scale_cues) - {"keypoints"})}
        if not tracks:
            continue
        observed: dict[int, dict[int, np.ndarray]] = {}
        for frame in TrackOutput.open(store.path(TrackOutput.stage, track_key)).frames():
            for person in frame.persons:
                if person.track_id in tracks:
                    observed.setdefault(person.track_id, {})[frame.frame] = np.asarray(person.person.keypoints)
        fitted: dict[int, dict[int, FitFrame]] = {}
        for record in fit.frames():
            if record.track_id in tracks and record.observed:
                fitted.setdefault(record.track_id, {})[record.frame] = record
        clip = out.setdefault(manifest.unit, ArchiveWindows())
        for track_id, track in tracks.items():
            frames = sorted(set(observed.get(track_id, {})) & set(fitted.get(track_id, {})))
            phenotype = np.array([track.phenotype[n] for n in PHENOTYPE_LABELS])
            for start in range(0, len(frames), WINDOW):
                chunk = frames[start : start + WINDOW]
                pad = [chunk[-1]] * (WINDOW - len(chunk))
                clip.keypoints.append(np.stack([observed[track_id][f] for f in chunk + pad]))
                clip.mask.append(np.arange(WINDOW) < len(chunk))
                clip.orient.append(np.stack([fitted[track_id][f].global_orient for f in chunk + pad]))
                clip.pose.append(np.stack([np.reshape(fitted[track_id][f].body_pose, (-1, 3)) for f in chunk + pad]))
                clip.phenotype.append(phenotype)
                clip.height.append(track.height_m)
                clip.track.append(track_id)
    return {c: w for c, w in out.items() if len(w)}


def _merge(parts: list[ArchiveWindows]) -> ArchiveWindows:
    merged = ArchiveWindows()
    for part in parts:
        for name in ("keypoints", "mask", "phenotype", "height", "orient", "pose", "track"):
            getattr(merged, name).extend(getattr(part, name))
    return merged


def _scores(estimator: KeypointEstimator, windows: Windows, config: TrainConfig) -> dict[str, float]:
    """Mean |height error| % and age-parameter MAE of ``estimator`` on held-back windows."""
    stats = estimator.target_scaling
    prediction = predict(estimator.net, windows, stats, config, seed=0)
    targets = windows.targets.numpy()
    true_h, pred_h = np.exp(targets[:, 1]), np.exp(prediction["mean"][:, 1])
    return {
        "height_abs_err_pct": round(float(np.mean(np.abs(pred_h - true_h) / true_h) * 100), 2),
        "age_param_mae": round(float(np.mean(np.abs(prediction["mean"][:, 0] - targets[:, 0]))), 4),
        "windows": int(len(targets)),
    }


def finetune(
    work_dir: Path,
    out_dir: Path,
    *,
    base: Path | None = None,
    holdout: float = 0.25,
    epochs: int = 20,
    learning_rate: float = 3e-4,
    seed: int = 0,
    include_keypoints_only: bool = False,
) -> dict:
    """Fine-tune the estimator on ``work_dir``'s fits; write weights and a report to ``out_dir``.

    Returns the report: clips and windows trained on and held back, and the held-back scores
    before and after.

    Raises:
        InputError: fewer than two clips with usable fits under ``work_dir``.
    """
    clips = collect(work_dir, include_keypoints_only=include_keypoints_only)
    if len(clips) < 2:
        raise InputError(
            work_dir,
            f"{len(clips)} clip(s) with anny fits that have a scale cue; fine-tuning needs at least two "
            "(one to train on, one to hold back)" + ("" if include_keypoints_only else "; --include-keypoints-only takes every fit"),
        )
    order = sorted(clips)
    rng = np.random.default_rng(seed)
    rng.shuffle(order)
    n_held = min(len(order) - 1, max(1, round(holdout * len(order))))
    held, trained = order[:n_held], order[n_held:]
    train_windows = _merge([clips[c] for c in trained]).windows()
    held_windows = _merge([clips[c] for c in held]).windows()
    estimator = KeypointEstimator.load(base)
    config = TrainConfig(**{**estimator.meta["train_config"], "seed": seed})
    before = _scores(estimator, held_windows, config)
    torch.manual_seed(seed)
    net = estimator.net
    stats = estimator.target_scaling
    fit_network(net, train_windows, stats, config, epochs=epochs, learning_rate=learning_rate)
    tuned = KeypointEstimator(net, estimator.meta, estimator.path)
    after = _scores(tuned, held_windows, config)
    prediction = predict(net, held_windows, stats, config, seed=0)
    meta = dict(estimator.meta)
    # Never narrower than the shipped calibration: a few held-back clips are a small sample.
    meta["sd_calibration"] = [max(a, b) for a, b in zip(estimator.meta["sd_calibration"], calibration(prediction, held_windows.targets.numpy()))]
    meta["fine_tuned"] = {"base_weights_sha256": estimator.meta["weights_sha256"], "epochs": epochs, "learning_rate": learning_rate, "seed": seed}
    meta.pop("weights_sha256", None)
    weights = save(net, meta, out_dir)
    report = {
        "weights": str(weights),
        "clips_trained": len(trained),
        "clips_held_back": len(held),
        "windows_trained": len(train_windows),
        "held_back_before": before,
        "held_back_after": after,
        "include_keypoints_only": include_keypoints_only,
    }
    (out_dir / REPORT_FILE).write_text(json.dumps(report, indent=2) + "\n", encoding="utf-8")
    return report
