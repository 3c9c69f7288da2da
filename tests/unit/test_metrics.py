"""Metrics against small hand-computed examples."""

from __future__ import annotations

import numpy as np
import pytest

from anonymizer.metrics.pose import BODY_JOINTS, mpjpe_mm, pa_mpjpe_mm, pck


def _skeleton(rng):
    return rng.normal(size=(1, 23, 3))


def test_mpjpe_hand_computed():
    truth = np.zeros((1, 23, 3))
    pred = np.zeros((1, 23, 3))
    # Move one body joint (left wrist, index 9) by 12 mm: mean over 12 body joints = 1 mm.
    pred[0, 9, 0] = 0.012
    assert mpjpe_mm(pred, truth) == pytest.approx(1.0)
    # A global shift is removed by the pelvis alignment.
    assert mpjpe_mm(truth + 0.5, truth) == pytest.approx(0.0)


def test_pa_mpjpe_removes_similarity_transform():
    rng = np.random.default_rng(0)
    truth = _skeleton(rng)
    angle = 0.7
    rot = np.array([[np.cos(angle), -np.sin(angle), 0], [np.sin(angle), np.cos(angle), 0], [0, 0, 1]])
    pred = 1.3 * truth @ rot.T + np.array([1.0, -2.0, 0.5])
    assert pa_mpjpe_mm(pred, truth) == pytest.approx(0.0, abs=1e-9)
    assert mpjpe_mm(pred, truth) > 100


def test_pck_hand_computed():
    truth = np.zeros((1, 4, 2))
    pred = np.array([[[0, 0], [4, 0], [6, 0], [20, 0]]], dtype=float)
    boxes = np.array([[0, 0, 50, 100]])  # larger side 100 px
    assert pck(pred, truth, boxes, 0.05) == pytest.approx(0.5)  # within 5 px: 2 of 4
    assert pck(pred, truth, boxes, 0.1) == pytest.approx(0.75)  # within 10 px: 3 of 4
    assert pck(pred, truth, boxes, 0.1, valid=np.array([[True, False, False, True]])) == pytest.approx(0.5)


def test_body_joints_are_the_twelve_limb_joints():
    assert len(BODY_JOINTS) == 12 and BODY_JOINTS[0] == 5 and BODY_JOINTS[-1] == 16


def test_height_metrics_hand_computed():
    from anonymizer.metrics.height import ahd_m, aphd_pct

    true = np.array([1.0, 2.0])
    fitted = np.array([0.9, 2.2])
    assert ahd_m(fitted, true) == pytest.approx(0.15)
    # (1.0 - 0.9)/1.0 = +10 %, (2.0 - 2.2)/2.0 = -10 %: signed mean 0.
    assert aphd_pct(fitted, true) == pytest.approx(0.0)
    assert aphd_pct(np.array([0.9]), np.array([1.0])) == pytest.approx(10.0)
