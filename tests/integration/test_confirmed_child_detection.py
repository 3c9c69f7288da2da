"""A small, crawling, dimly lit child: found in more frames where the steward confirms a child.

Each clip (1.6 s at 10 fps, 640 x 360) is the demo's anny child (:mod:`anonymizer.demo.synth`)
crawling 4.5-5 m from the camera, its frames darkened to an eighth and given sensor noise: the
default person detector misses the child in many frames. The same frames go through the
keypoints stage's detector and the tracker twice, with today's thresholds and with those of a
session whose override names a roster child (``for_confirmed_child``), and are scored against
the truth as ``benchmarks/tracking.py`` scores them: the confirmed run finds the child in more
frames, and neither run invents a track.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

from anonymizer.core.records import FrameDetections
from anonymizer.detect.registry import create_detector
from anonymizer.keypoints.config import KeypointsConfig
from anonymizer.track.clip import track_clip, tracked_frames
from anonymizer.track.config import TrackConfig
from anonymizer.track.evaluation import score_clip

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "unit"))
from track_scenes import Truth  # noqa: E402

pytestmark = pytest.mark.slow

# (seed, age in years, distance in metres) of each clip; light and noise below.
CLIPS = [(5, 1.0, 5.0), (7, 1.0, 4.5), (4, 1.5, 5.0)]
LIGHT = 0.12
NOISE = 4.0


def _clip(seed: int, age: float, distance: float):
    from anonymizer.demo.synth import SynthSpec, iter_frames

    spec = SynthSpec(age_years=age, action="crawl", seconds=1.6, fps=10, width=640, height=360, distance_m=distance, seed=seed)
    rng = np.random.default_rng(seed)
    images, truth = [], []
    for image, frame in iter_frames(spec):
        images.append(np.clip(image.astype(np.float32) * LIGHT + rng.normal(0, NOISE, image.shape), 0, 255).astype(np.uint8))
        points = np.array(frame.keypoints2d)
        pad = 0.1 * np.ptp(points[:, 1])
        truth.append([Truth(0, points, (*(points.min(0) - pad), *(points.max(0) + pad)))])
    return images, truth


def _scores(images, truth, keypoints: KeypointsConfig, track: TrackConfig):
    with create_detector(keypoints) as detector:
        detections = [FrameDetections(frame=i, persons=detector.detect(image)) for i, image in enumerate(images)]
    result = track_clip(detections, track)
    return score_clip(truth, list(tracked_frames(detections, result, include_flagged=True)))


@pytest.fixture(scope="module")
def runs():
    out = []
    for seed, age, distance in CLIPS:
        images, truth = _clip(seed, age, distance)
        plain = _scores(images, truth, KeypointsConfig(), TrackConfig())
        confirmed = _scores(images, truth, KeypointsConfig().for_confirmed_child(), TrackConfig().for_confirmed_child())
        out.append((len(images), plain, confirmed))
    return out


def test_a_confirmed_child_is_found_in_more_frames(runs):
    gained = 0
    for n_frames, plain, confirmed in runs:
        found_plain, found_confirmed = round(plain.found_share[0] * n_frames), round(confirmed.found_share[0] * n_frames)
        print(f"child found in {found_plain} of {n_frames} frames plain, {found_confirmed} confirmed")
        assert found_confirmed > found_plain
        gained += found_confirmed - found_plain
    assert gained >= 6


def test_neither_run_invents_a_track(runs):
    for _, plain, confirmed in runs:
        for scores in (plain, confirmed):
            assert scores.false_tracks == 0 and scores.double_frames == 0 and scores.id_switches == 0
