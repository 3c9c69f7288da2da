"""People the MediaPipe detector's plain passes miss: lying sideways in dim light, small and far,
and cut by the frame's edge. Frames are anny renders (:mod:`anonymizer.demo.scene`); every
case runs for two seeds, some also moved by a pixel, and the bounds are about twice the errors
measured."""

from __future__ import annotations

import numpy as np
import pytest

from anonymizer.core.records import KEYPOINT_NAMES
from anonymizer.detect.config import MediaPipeConfig
from anonymizer.detect.mediapipe_tasks import (
    DIM_MAX_GAIN,
    MASK_VALUE,
    MediaPipePoseDetector,
    brightened,
    padded_crop,
    square_region,
)
from anonymizer.detect.similarity import oks

WIDTH, HEIGHT = 640, 480
BODY = [KEYPOINT_NAMES.index(n) for n in KEYPOINT_NAMES[5:17]]  # shoulders to ankles
MIN_OKS = 0.7
# Keypoint error as a share of the person's larger side: measured at most 0.02 (median) and
# 0.06 (worst body joint) on these renders.
MAX_MEDIAN_ERROR = 0.04
MAX_BODY_ERROR = 0.12
# A child 70 px high is coarser: measured up to 0.047 (median) and 0.22 (worst joint, 15 px).
SMALL_MAX_MEDIAN_ERROR = 0.08
SMALL_MAX_BODY_ERROR = 0.35


@pytest.fixture(scope="module")
def detector():
    with MediaPipePoseDetector(MediaPipeConfig()) as mediapipe_detector:
        yield mediapipe_detector


def _render(walkers, n_frames: int = 1, seed: int = 0):
    from anonymizer.demo.scene import SceneSynth

    with SceneSynth(walkers, WIDTH, HEIGHT, seed=seed) as synth:
        return list(synth.frames(n_frames))


def _turned(image: np.ndarray, points: np.ndarray, quarters: int) -> tuple[np.ndarray, np.ndarray]:
    """``image`` turned ``quarters`` quarter turns anticlockwise (np.rot90), and (N, 2) pixel points with it."""
    width = image.shape[1]
    out = np.ascontiguousarray(np.rot90(image, quarters))
    points = np.asarray(points, dtype=np.float64)
    for _ in range(quarters % 4):
        points = np.column_stack([points[:, 1], width - 1 - points[:, 0]])
        width = out.shape[1] if width == image.shape[1] else image.shape[1]
    return out, points


def _dimmed(image: np.ndarray, light: float, seed: int) -> np.ndarray:
    """``image`` in ``light`` of its light, with a little sensor noise."""
    noise = np.random.default_rng(seed).normal(0.0, 2.0, image.shape)
    return np.clip(image * light + noise, 0, 255).astype(np.uint8)


def _shifted(image: np.ndarray, points: np.ndarray, dx: int, dy: int) -> tuple[np.ndarray, np.ndarray]:
    return np.ascontiguousarray(np.roll(image, (dy, dx), axis=(0, 1))), points + (dx, dy)


def _best(people, truth_px: np.ndarray) -> tuple[float, float, float]:
    """(OKS, median error, worst body-joint error) of the detection closest to ``truth_px`` (23, 2);
    errors as shares of the true keypoints' larger side."""
    if not people:
        return 0.0, np.inf, np.inf
    span = truth_px.max(0) - truth_px.min(0)
    truth = np.column_stack([truth_px, np.ones(len(truth_px))])[None]
    similarity = oks(truth, np.array([p.keypoints for p in people]), np.array([span.prod()]))[0]
    best = int(np.argmax(similarity))
    error = np.linalg.norm(np.array(people[best].keypoints)[:, :2] - truth_px, axis=1) / span.max()
    return float(similarity[best]), float(np.median(error)), float(error[BODY].max())


def test_dim_frames_are_brightened_for_the_detector_only():
    rng = np.random.default_rng(0)
    bright = rng.integers(0, 256, (48, 64, 3), dtype=np.uint8)
    assert brightened(bright) is bright
    dim = (bright * 0.1).astype(np.uint8)
    lifted = brightened(dim)
    assert lifted.dtype == np.uint8 and lifted.shape == dim.shape
    assert np.percentile(lifted.mean(2), 99) > 3 * np.percentile(dim.mean(2), 99)
    black = np.zeros((48, 64, 3), np.uint8)
    black[0, 0] = 2  # a nearly black frame gets the capped gain, not one that makes noise bright
    assert brightened(black).max() <= 2 * DIM_MAX_GAIN


def test_crops_reach_past_the_frame_filled_grey():
    image = np.arange(6 * 8 * 3, dtype=np.uint8).reshape(6, 8, 3)
    inside = padded_crop(image, (1, 1, 5, 4))
    assert np.array_equal(inside, image[1:4, 1:5])
    beyond = padded_crop(image, (-2, 3, 10, 9))
    assert beyond.shape == (6, 12, 3)
    assert np.array_equal(beyond[:3, 2:10], image[3:6])
    assert (beyond[3:] == MASK_VALUE).all() and (beyond[:, :2] == MASK_VALUE).all() and (beyond[:, 10:] == MASK_VALUE).all()
    assert square_region((600, 100, 640, 300), 1.5) == (470, 50, 770, 350)  # centred, not shifted inside
    assert square_region((10, 10, 12, 14), 2.0, min_side=64) == (-21, -20, 43, 44)


@pytest.mark.parametrize("seed", [1, 2])
def test_a_dim_infant_lying_sideways_is_found(detector, seed):
    """A 1-year-old in 7 % of the light, the frame turned a quarter either way (lying on the side
    of the image), and moved by a pixel: BlazePose alone found none of these."""
    from anonymizer.demo.scene import Walker

    (frame,) = _render([Walker(age_years=1.0, start=(0.4 * (seed - 1.5), 3.5), yaw_deg=10 * seed, seed=seed)], seed=seed)
    truth = frame.people[0].keypoints_px
    for quarters in (1, 3):
        image, points = _turned(_dimmed(frame.image, 0.07, seed), truth, quarters)
        for dx, dy in ((0, 0), (1, -1)):
            moved, moved_points = _shifted(image, points, dx, dy)
            detector.reset()
            people = detector.detect(moved)
            similarity, median, worst = _best(people, moved_points)
            case = f"turned {quarters}, moved ({dx}, {dy})"
            assert len(people) == 1, case
            assert similarity >= MIN_OKS, (case, similarity)
            assert median < MAX_MEDIAN_ERROR and worst < MAX_BODY_ERROR, (case, median, worst)


@pytest.mark.parametrize("seed", [1, 2])
def test_a_small_far_child_beside_an_adult_is_found(detector, seed):
    """A 3-year-old 8 m away, under a sixth of the frame's height, beside an adult 3.5 m away: the
    whole frame and the 2 x 2 tiles miss the child; a crop on the person segmentation's blob does not."""
    from anonymizer.demo.scene import Walker

    walkers = [
        Walker(age_years=3.0, start=(0.8 * (seed - 1.5) * 2, 8.2), yaw_deg=15, seed=seed + 10),
        Walker(age_years=30.0, start=(-1.2, 3.5), yaw_deg=-20, seed=seed + 20),
    ]
    (frame,) = _render(walkers, seed=seed)
    child, adult = frame.people
    assert child.box[3] - child.box[1] < HEIGHT / 6
    for dx, dy in ((0, 0), (-1, 1)):
        image, _ = _shifted(frame.image, child.keypoints_px, dx, dy)
        detector.reset()
        people = detector.detect(image)
        assert len(people) == 2, (dx, dy, len(people))
        for person, max_median, max_worst in ((child, SMALL_MAX_MEDIAN_ERROR, SMALL_MAX_BODY_ERROR), (adult, MAX_MEDIAN_ERROR, MAX_BODY_ERROR)):
            similarity, median, worst = _best(people, person.keypoints_px + (dx, dy))
            assert similarity >= MIN_OKS, (person.person, similarity)
            assert median < max_median and worst < max_worst, (person.person, median, worst)


@pytest.mark.parametrize("seed", [1, 2])
def test_a_child_walking_out_at_the_frame_edge_stays_found(detector, seed):
    """A 2.5-year-old walks out of the frame's right edge beside an adult: while more than a third
    of them shows, a crop around where they were going, reaching past the edge, finds them (the
    follow crop, kept inside the frame, lost them for the last 4-5 frames)."""
    from anonymizer.demo.scene import Walker

    walkers = [
        Walker(age_years=2.5, start=(1.05, 2.3), velocity=(0.25, 0.0), yaw_deg=70, gait_hz=1.2, seed=seed),
        Walker(age_years=32.0, start=(-0.6, 3.4), yaw_deg=20, gender=0.1, seed=seed + 5),
    ]
    frames = _render(walkers, n_frames=24, seed=seed)
    assert frames[-1].people[0].visible_fraction < 0.45 and frames[-1].people[0].box[2] == WIDTH
    detector.reset()
    missed = []
    for frame in frames:
        people = detector.detect(frame.image)
        child, adult = frame.people
        if child.visible_fraction > 0.35 and _best(people, child.keypoints_px)[0] < 0.5:
            missed.append(frame.index)
        assert _best(people, adult.keypoints_px)[0] >= MIN_OKS, frame.index
        assert len(people) <= 2, frame.index
    assert not missed, missed


@pytest.mark.parametrize("seed", [1, 2])
def test_a_crop_turned_upright_maps_back_to_the_frame(detector, seed):
    """The upright search of a sideways blob: the landmarker sees the crop turned, the keypoints
    come back in the frame's pixels (a child lying along the image, turned upright, stands)."""
    from anonymizer.demo.scene import Walker

    (frame,) = _render([Walker(age_years=4.0, start=(0.3 * (seed - 1.5), 2.5), yaw_deg=-15, seed=seed + 40)], seed=seed)
    image, points = _turned(frame.image, frame.people[0].keypoints_px, 1)  # lying: head to the left
    height, width = image.shape[:2]
    assert np.ptp(points[:, 0]) > 2 * np.ptp(points[:, 1])
    detector.reset()
    kept, held = [], []
    detector._search(np.array(image), (0, 0, width, height), kept, held, crop=True, upright=True)
    people = kept + held
    assert len(people) == 1
    error = np.linalg.norm(people[0].points[:, :2] - points, axis=1) / np.ptp(points, axis=0).max()
    assert np.median(error) < MAX_MEDIAN_ERROR and error[BODY].max() < MAX_BODY_ERROR, (np.median(error), error[BODY].max())


@pytest.mark.parametrize("shape", [(1, 1), (2, 1), (1, 3)])
def test_tiny_frames_and_empty_tiles_do_not_abort_the_process(detector, shape):
    """A 1-pixel video cuts into empty tiles; MediaPipe's segmentation aborts the whole process on
    an empty image (the suite died of it), so the detector must never hand it one."""
    detector.reset()
    assert detector.detect(np.zeros((*shape, 3), np.uint8)) == []
    assert detector.detect(np.full((*shape, 3), 200, np.uint8)) == []
