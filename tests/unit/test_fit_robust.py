"""The fit corrects the detector: swapped sides, a limb on the wrong person and one-frame jumps
are screened out, and points off the image are left to the prior and marked unobserved."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from anonymizer.core.records import Camera
from anonymizer.fit.aionhmr import fit_sequence, fit_track
from anonymizer.fit.config import FitConfig
from anonymizer.fit.losses import project
from anonymizer.fit.screening import MIRROR, screen_keypoints
from anonymizer.metrics.pose import BODY_JOINTS, pck

_LEGS = list(range(13, 23))  # knees, ankles, feet


def _walker(frames: int = 20, seed: int = 0, jitter_px: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """(T, 23, 2) true pixels of a stick figure walking right, and (T, 23, 3) detections of them
    with ``jitter_px`` noise at confidence 0.9. Left points lie right of the right ones (facing
    the camera), so an exchange is visible; the arms and legs swing."""
    rng = np.random.default_rng(seed)
    base = np.array([
        [0, -60], [4, -64], [-4, -64], [8, -62], [-8, -62], [20, -40], [-20, -40], [26, -15], [-26, -15], [28, 10], [-28, 10],
        [12, 20], [-12, 20], [14, 60], [-14, 60], [15, 100], [-15, 100], [20, 108], [-10, 108], [22, 106], [-12, 106], [13, 104], [-17, 104],
    ], dtype=float)  # fmt: skip
    t = np.arange(frames)
    truth = np.repeat(base[None], frames, 0) + np.stack([200 + 3.0 * t, 220 + 0 * t], -1)[:, None]
    swing = 10 * np.sin(2 * np.pi * t / 16)
    truth[:, [7, 9], 0] += swing[:, None] * np.array([0.5, 1.0])
    truth[:, [8, 10], 0] -= swing[:, None] * np.array([0.5, 1.0])
    truth[:, [13, 15, 17, 19, 21], 0] -= swing[:, None] * 0.8
    truth[:, [14, 16, 18, 20, 22], 0] += swing[:, None] * 0.8
    detected = np.concatenate([truth + rng.normal(0, jitter_px, truth.shape), np.full((frames, 23, 1), 0.9)], -1)
    return truth, detected


def test_screening_undoes_swaps_and_cuts_a_one_frame_jump():
    truth, det = _walker()
    det[5, :, :2] = det[5, list(MIRROR), :2]  # the whole body exchanged
    legs_pairs = [(13, 14), (15, 16), (17, 18), (19, 20), (21, 22)]
    for a, b in legs_pairs:
        det[11, [a, b], :2] = det[11, [b, a], :2]  # the legs exchanged
    det[8, 9, :2] += (45.0, -30.0)  # the left wrist thrown off for one frame
    det[14, [8, 10], :2] += 70.0  # the right arm snapped to someone beside, for one frame
    out = screen_keypoints(det, 640, 480, min_confidence=0.3, temporal_scale=0.25, swap_gain=0.05)
    assert out.swapped["body"] == 1 and out.swapped["legs"] == 1
    assert np.abs(out.uv[[5, 11]] - truth[[5, 11]]).max() < 5.0
    assert out.weight[8, 9] == 0.0 and out.weight[14, 8] == 0.0 and out.weight[14, 10] == 0.0
    # Everything else keeps most of its confidence (the walker moves; nothing else is wrong).
    others = np.ones_like(out.weight, dtype=bool)
    others[8, 9] = others[14, 8] = others[14, 10] = False
    assert out.weight[others].min() > 0.6
    # Screening off: the detections stand as they are.
    plain = screen_keypoints(det, 640, 480, min_confidence=0.3, temporal_scale=0.0, swap_gain=0.0)
    assert plain.weight[8, 9] == pytest.approx(0.9) and np.array_equal(plain.uv, det[..., :2])


def test_screening_drops_points_off_the_image_and_below_confidence():
    _, det = _walker()
    det[:, _LEGS, 1] += 300.0  # legs below the bottom edge, still reported at 0.9
    det[:, 0, 2] = 0.2
    out = screen_keypoints(det, 640, 480, min_confidence=0.3, temporal_scale=0.25, swap_gain=0.05)
    assert not out.in_frame[:, _LEGS].any() and out.in_frame[:, :13].all()
    assert (out.weight[:, _LEGS] == 0).all() and (out.weight[:, 0] == 0).all()
    assert (out.weight[:, 1:13] > 0).all()


def _synthetic_clip(seed: int, action: str, frames: int):
    from anonymizer.demo.synth import SynthSpec, synthesize_truth

    spec = SynthSpec(age_years=4.0, action=action, distance_m=3.0, seconds=frames / 25, fps=25, width=640, height=480, seed=seed)
    truth = synthesize_truth(spec)
    return truth.camera, np.array([f.keypoints2d for f in truth.frames]), np.array([f.joints3d for f in truth.frames])


def _inject_detector_errors(true2d: np.ndarray, seed: int) -> np.ndarray:
    """Detections of ``true2d`` with 1.5 px jitter and, in frames the seed picks, each of a
    detector's gross errors: left and right exchanged (whole body, legs), an arm snapped to a
    person beside for two frames, a wrist jumping for one."""
    rng = np.random.default_rng(seed)
    frames = len(true2d)
    size = float((true2d.max(1) - true2d.min(1)).max())
    det = true2d + rng.normal(0, 1.5, true2d.shape)
    picks = rng.permutation(np.arange(2, frames - 3))
    det[picks[0]] = det[picks[0]][list(MIRROR)]
    det[picks[1]] = det[picks[1]][list(MIRROR)]
    legs = list(range(13, 23))
    det[picks[2], legs] = det[picks[2]][[MIRROR[k] for k in legs]]
    side = int(rng.integers(2))
    det[picks[3] : picks[3] + 2, [7 + side, 9 + side]] += (0.45 * size, 0.05 * size)
    for k in (9, 10):
        det[picks[4 + k - 9], k] += rng.normal(0, 0.3 * size, 2)
    return np.concatenate([det, np.full((frames, 23, 1), 0.9)], -1)


@pytest.fixture(scope="module")
def body():
    from anonymizer.body.anny_model import AnnyBody

    return AnnyBody()


@pytest.mark.parametrize("seed", [0, 1])
def test_fit_beats_the_detector_it_is_fitted_to(body, seed):
    camera, true2d, _ = _synthetic_clip(seed, "walk", 16)
    det = _inject_detector_errors(true2d, seed)
    boxes = np.concatenate([true2d.min(1), true2d.max(1)], 1)
    joints = list(BODY_JOINTS)
    config = FitConfig(estimator="none")
    fit = next(iter(fit_sequence(body, camera, det, config)))
    uv = project(torch.as_tensor(fit.joints3d), camera.fx, camera.fy, camera.cx, camera.cy).numpy()
    det_pck = pck(det[:, joints, :2], true2d[:, joints], boxes, 0.05)
    fit_pck = pck(uv[:, joints], true2d[:, joints], boxes, 0.05)
    # Trusting every detection (screening and reweighting off) the fit's PCK is the detector's
    # within +-0.01 on such clips (benchmarks/fit_vs_detector.py), so this fails without them.
    assert fit_pck > det_pck + 0.08, (fit_pck, det_pck)
    # The rejected points are not reported as observed; the others are.
    assert fit.joints_observed.shape == (16, 23)
    assert fit.joints_observed[:, joints].mean() > 0.85


def test_legs_out_of_view_are_left_to_the_prior_and_unobserved(body):
    full, true2d, _ = _synthetic_clip(3, "sit", 6)
    # The image ends above the knees: a baby in a high chair seen from the table.
    bottom = int(true2d[:, [11, 12], 1].max() + 0.3 * (true2d[:, 13, 1].mean() - true2d[:, 11, 1].mean()))
    camera = Camera(fx=full.fx, fy=full.fy, cx=full.cx, cy=full.cy, width=full.width, height=bottom)
    rng = np.random.default_rng(3)
    det = np.concatenate([true2d + rng.normal(0, 1.0, true2d.shape), np.full((6, 23, 1), 0.9)], -1)
    assert (det[:, _LEGS, 1] > bottom).all()
    noisy = det.copy()
    # What a detector guesses below the edge: confident points scattered off the image.
    noisy[:, _LEGS, :2] += rng.normal(0, 60.0, (6, len(_LEGS), 2)) + (0.0, 80.0)
    noisy[:, _LEGS, 1] = np.maximum(noisy[:, _LEGS, 1], bottom + 5.0)
    missing = det.copy()
    missing[:, _LEGS, 2] = 0.0
    config = FitConfig(estimator="none", temporal_outlier_scale=0.0, swap_min_gain=0.0)
    guessed = fit_track(body, camera, noisy, config)
    prior_only = fit_track(body, camera, missing, config)
    assert not guessed.joints_observed[:, _LEGS].any()
    assert guessed.joints_observed[:, [5, 6, 11, 12]].all()
    # The legs are where the priors put them without any leg points, not where the noise is.
    pelvis = lambda j: (j[:, 11] + j[:, 12]) / 2  # noqa: E731
    legs_g = guessed.joints3d[:, _LEGS] - pelvis(guessed.joints3d)[:, None]
    legs_p = prior_only.joints3d[:, _LEGS] - pelvis(prior_only.joints3d)[:, None]
    assert np.linalg.norm(legs_g - legs_p, axis=-1).mean() < 0.02  # metres
    # The same guesses inside a taller image are fitted, and pull the legs far off: the check
    # above would see it.
    inside = fit_track(body, full, noisy, config.model_copy(update={"reweight_rounds": 0}))
    legs_i = inside.joints3d[:, _LEGS] - pelvis(inside.joints3d)[:, None]
    assert inside.joints_observed[:, _LEGS].mean() > 0.5  # those the noise left inside the image
    assert np.linalg.norm(legs_i - legs_p, axis=-1).mean() > 0.06


@pytest.mark.parametrize("seed", [3, 4])
def test_faint_legs_inside_the_image_are_left_to_the_prior_and_unobserved(body, seed):
    """Legs hidden behind a high chair's tray are inside the image, and a detector still guesses
    them, at a low confidence: below the floor they are not fitted (weighted by their small
    confidence, scattered guesses moved the legs 15-59 cm from the prior's) nor reported seen."""
    full, true2d, _ = _synthetic_clip(seed, "sit", 6)
    rng = np.random.default_rng(seed)
    det = np.concatenate([true2d + rng.normal(0, 1.0, true2d.shape), np.full((6, 23, 1), 0.9)], -1)
    config = FitConfig(estimator="none", temporal_outlier_scale=0.0, swap_min_gain=0.0)
    missing = det.copy()
    missing[:, _LEGS, 2] = 0.0
    prior_only = fit_track(body, full, missing, config)
    pelvis = lambda j: (j[:, 11] + j[:, 12]) / 2  # noqa: E731
    legs_p = prior_only.joints3d[:, _LEGS] - pelvis(prior_only.joints3d)[:, None]
    for confidence in (0.05, 0.25):
        faint = det.copy()
        faint[:, _LEGS, :2] += rng.normal(0, 60.0, (6, len(_LEGS), 2)) + (0.0, 40.0)
        faint[:, _LEGS, 1] = np.minimum(faint[:, _LEGS, 1], full.height - 2)
        faint[:, _LEGS, 2] = confidence
        assert confidence < config.min_keypoint_confidence
        fit = fit_track(body, full, faint, config)
        legs = fit.joints3d[:, _LEGS] - pelvis(fit.joints3d)[:, None]
        assert np.linalg.norm(legs - legs_p, axis=-1).mean() < 0.02, confidence  # metres
        assert not fit.joints_observed[:, _LEGS].any() and fit.joints_observed[:, [5, 6, 11, 12]].all()


def test_fit_records_carry_the_per_joint_flags_and_interpolated_frames_see_nothing(body):
    from anonymizer.core.records import FitFrame
    from anonymizer.fit.aionhmr import TrackFitResult
    from anonymizer.fit.stage import _records

    nb = len(body.pose_bones)
    seen = np.ones((2, 23), dtype=bool)
    seen[1, _LEGS] = False  # the second fitted frame had its legs out of view
    piece = TrackFitResult(
        phenotype=np.full(6, 0.5), height_m=1.0, height_sd_m=0.1, cues=[], age_years=4.0,
        global_orient=np.zeros((2, 3)), transl=np.tile([0.0, 0.0, 3.0], (2, 1)), body_pose=np.zeros((2, nb, 3)),
        joints3d=np.zeros((2, 23, 3)), error_px=np.ones(2), frames=np.arange(2), joints_observed=seen,
    )  # fmt: skip
    records = list(_records(body, 7, np.array([10, 12]), iter([piece])))
    assert [r.frame for r in records] == [10, 11, 12] and [r.observed for r in records] == [True, False, True]
    assert records[0].joints_observed == [True] * 23
    assert records[1].joints_observed == [False] * 23  # interpolated
    assert records[2].joints_observed == seen[1].tolist()
    # Records written before the flags existed still read.
    old = records[0].model_dump(mode="json")
    del old["joints_observed"]
    assert FitFrame.model_validate(old).joints_observed is None
