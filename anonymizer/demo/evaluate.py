"""Accuracy of a run's fit against synthetic ground truth."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from anonymizer.metrics.pose import mpjpe_mm, pa_mpjpe_mm


def evaluate_fit(fit_dir: Path, truth) -> dict[str, float]:
    """Compare the longest fitted track with the ground truth's single person.

    Returns PA-MPJPE and MPJPE (mm) over frames both hold, and the height error in cm
    (fitted minus true).
    """
    from anonymizer.fit.stage import load_fit

    _, tracks, frames = load_fit(fit_dir)
    if not tracks:
        return {"pa_mpjpe_mm": float("nan"), "mpjpe_mm": float("nan"), "height_error_cm": float("nan"),
                "true_height_m": truth.height_m, "fitted_height_m": float("nan"), "frames": 0}
    track = max(tracks, key=lambda t: t.n_frames)
    fitted = {r.frame: np.asarray(r.joints3d) for r in frames if r.track_id == track.track_id}
    gt = {f.frame: np.asarray(f.joints3d) for f in truth.frames}
    common = sorted(set(fitted) & set(gt))
    pred = np.stack([fitted[f] for f in common])
    true = np.stack([gt[f] for f in common])
    return {
        "pa_mpjpe_mm": pa_mpjpe_mm(pred, true),
        "mpjpe_mm": mpjpe_mm(pred, true),
        "height_error_cm": (track.height_m - truth.height_m) * 100,
        "true_height_m": truth.height_m,
        "fitted_height_m": track.height_m,
        "frames": len(common),
    }
