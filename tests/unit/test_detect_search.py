"""A confirmed child's search at the detector: the lowered threshold only adds people to the plain one's."""

from __future__ import annotations

import numpy as np
import pytest

from anonymizer.core.records import FACE_KEYPOINTS, NUM_KEYPOINTS, Person2D
from anonymizer.detect.base import FakeDetector
from anonymizer.detect.config import DetectorKind
from anonymizer.detect.registry import DETECTORS, create_detector
from anonymizer.detect.search import AddingDetector, added_persons
from anonymizer.keypoints.config import ConfirmedChildKeypointsConfig, KeypointsConfig

FRAME = np.zeros((360, 640, 3), np.uint8)


def _person(rng: np.random.Generator, box: tuple[float, float, float, float], score: float, face=None) -> Person2D:
    """Body points anywhere in ``box``, the face at its top centre (or at ``face``, x y px)."""
    x0, y0, x1, y1 = box
    xy = rng.uniform((x0, y0), (x1, y1), size=(NUM_KEYPOINTS, 2))
    centre = np.array(face if face is not None else ((x0 + x1) / 2, y0 + 0.08 * (y1 - y0)))
    xy[list(FACE_KEYPOINTS)] = centre + rng.uniform(-1.5, 1.5, (len(FACE_KEYPOINTS), 2))
    return Person2D(box=box, score=score, keypoints=[(float(x), float(y), 0.9) for x, y in xy])


def _jittered(rng: np.random.Generator, box, jitter: float) -> tuple[float, float, float, float]:
    return tuple(float(v) for v in np.asarray(box) + rng.uniform(-jitter, jitter, 4))


@pytest.mark.parametrize("seed", range(6))
def test_a_plain_person_is_kept_unchanged_when_the_lowered_pass_reports_another_pose(seed):
    rng = np.random.default_rng(seed)
    # A child cut by the frame's left edge: plain finds them whole (244 px), the lowered pass as
    # a 104 px partial pose lying inside that box (less than half of it, more than half of its own).
    child = _person(rng, _jittered(rng, (0, 80, 120, 324), 1.5), 0.62)
    partial = _person(rng, _jittered(rng, (0, 150, 60, 254), 1.5), 0.71)
    # A pose two thirds inside the child's box, a third sticking out, is them again too.
    sideways = _person(rng, _jittered(rng, (40, 100, 160, 300), 1.5), 0.40)
    # A dim second child far off to the right, whom only the lowered threshold finds.
    far = _person(rng, _jittered(rng, (480, 200, 540, 300), 1.5), 0.35)
    plain_results = [[child]]
    lowered_results = [[partial, far, sideways]]
    with AddingDetector(FakeDetector(plain_results), FakeDetector(lowered_results)) as detector:
        found = detector.detect(FRAME)
    assert found[0] == child  # unchanged: same box, score and keypoints
    assert found[1:] == [far]


def test_only_people_overlapping_nobody_plain_are_added():
    rng = np.random.default_rng(3)
    adult = _person(rng, (300, 20, 420, 340), 0.9)
    # Cover of the adult's box well above and well below SEARCH_OVERLAP_COVER (0.5).
    inside = _person(rng, (370, 200, 450, 300), 0.4)  # 50 of 80 px wide inside: cover 0.62
    beside = _person(rng, (400, 200, 500, 300), 0.4)  # 20 of 100 px inside: cover 0.2
    around = _person(rng, (250, 0, 470, 360), 0.3)  # holds the whole adult
    # Less than half inside the adult's box, but with the adult's face: the adult again.
    same_face = _person(rng, (330, 20, 530, 120), 0.5, face=(362, 46))
    assert added_persons([adult], [inside, beside, around, same_face]) == [beside]
    assert added_persons([], [inside, beside]) == [inside, beside]
    assert added_persons([adult], []) == []


def test_a_frame_the_plain_pass_finds_nobody_in_takes_the_lowered_people():
    rng = np.random.default_rng(4)
    dim = _person(rng, (100, 100, 160, 200), 0.33)
    with AddingDetector(FakeDetector([[]]), FakeDetector([[dim]])) as detector:
        assert detector.detect(FRAME) == [dim]


def test_the_confirmed_child_config_keeps_the_plain_threshold():
    search = KeypointsConfig().for_confirmed_child()
    assert isinstance(search, ConfirmedChildKeypointsConfig)
    assert (search.min_detection_confidence, search.plain_detection_confidence) == (0.3, 0.5)
    assert search.plain() == KeypointsConfig()
    assert search.for_confirmed_child() == search
    # Nothing to lower: the plain config, and the plain key.
    assert KeypointsConfig(min_detection_confidence=0.2).for_confirmed_child() == KeypointsConfig(min_detection_confidence=0.2)
    with pytest.raises(ValueError):
        ConfirmedChildKeypointsConfig(min_detection_confidence=0.5, plain_detection_confidence=0.5)


def test_the_registry_runs_the_plain_threshold_first_only_for_a_confirmed_child(monkeypatch):
    made: list[float] = []

    def factory(config):
        made.append(config.min_detection_confidence)
        return FakeDetector([])

    monkeypatch.setitem(DETECTORS, DetectorKind.MEDIAPIPE_MULTIPOSE, factory)
    with create_detector(KeypointsConfig()) as detector:
        assert isinstance(detector, FakeDetector)
    assert made == [0.5]
    made.clear()
    with create_detector(KeypointsConfig().for_confirmed_child()) as detector:
        assert isinstance(detector, AddingDetector)
    assert made == [0.5, 0.3]
    assert detector.plain._closed and detector.lowered._closed
