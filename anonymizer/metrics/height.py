"""Height metrics of fitted subjects against their true heights.

AHD is the average absolute height difference in metres; APHD the average signed percentage
height difference, APHD = 100/N * sum_i (H*_i - H_i) / H*_i with H* the true and H the fitted
height (positive when the fit is too short), as in the AionHMR paper.
"""

from __future__ import annotations

import numpy as np


def ahd_m(fitted: np.ndarray, true: np.ndarray) -> float:
    fitted, true = np.asarray(fitted, dtype=np.float64), np.asarray(true, dtype=np.float64)
    return float(np.mean(np.abs(true - fitted)))


def aphd_pct(fitted: np.ndarray, true: np.ndarray) -> float:
    fitted, true = np.asarray(fitted, dtype=np.float64), np.asarray(true, dtype=np.float64)
    return float(100.0 * np.mean((true - fitted) / true))
