"""A confirmed child's search at the detector: the lowered threshold's people, the plain one's where it sees only part of them."""

from __future__ import annotations

import numpy as np
import pytest

from anonymizer.core.records import FACE_KEYPOINTS, NUM_KEYPOINTS, Person2D
from anonymizer.detect.base import FakeDetector
from anonymizer.detect.config import DetectorKind
from anonymizer.detect.registry import DETECTORS, create_detector
from anonymizer.detect.search import MIN_TWIN_HEIGHT, SearchDetector, searched_persons, twins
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
def test_a_plain_person_the_lowered_pass_sees_only_part_of_is_kept(seed):
    rng = np.random.default_rng(seed)
    # A child cut by the frame's left edge: plain finds them whole (244 px), the lowered pass as
    # a 104 px partial pose lying inside that box (0.43 of their height), and again as a 120 px
    # pose with their face (0.49 of it); a dim second child far off to the right only the lowered
    # threshold finds.
    child = _person(rng, _jittered(rng, (0, 80, 120, 324), 1.5), 0.62)
    partial = _person(rng, _jittered(rng, (0, 150, 60, 254), 1.5), 0.71)
    head = _person(rng, _jittered(rng, (10, 80, 110, 200), 1.5), 0.45, face=(60, 100))
    far = _person(rng, _jittered(rng, (480, 200, 540, 300), 1.5), 0.35)
    with SearchDetector(FakeDetector([[child]]), FakeDetector([[partial, far, head]])) as detector:
        found = detector.detect(FRAME)
    assert found == [child, far]  # the child unchanged: same box, score and keypoints


@pytest.mark.parametrize("seed", range(6))
def test_the_lowered_pass_poses_replace_a_plain_one_they_see_whole(seed):
    rng = np.random.default_rng(seed)
    # The plain threshold's pose of a mother spans her and the toddler she holds (a real clip's
    # frames); the lowered threshold sees each of them apart: the lowered poses are kept.
    spanning = _person(rng, _jittered(rng, (90, 110, 570, 350), 1.5), 0.61)
    mother = _person(rng, _jittered(rng, (190, 100, 460, 330), 1.5), 0.66)  # 0.96 of its height
    toddler = _person(rng, _jittered(rng, (420, 120, 600, 350), 1.5), 0.7)
    assert searched_persons([spanning], [mother, toddler]) == [mother, toddler]


@pytest.mark.parametrize("seed", range(4))
def test_the_twin_height_share_has_margin(seed):
    rng = np.random.default_rng(seed)
    person = _person(rng, _jittered(rng, (100, 40, 220, 340), 1.5), 0.8)  # 300 px tall
    short = _person(rng, _jittered(rng, (110, 150, 210, 300), 1.5), 0.6)  # 0.5 of them, inside
    tall = _person(rng, _jittered(rng, (105, 60, 215, 270), 1.5), 0.6)  # 0.7 of them, inside
    # 0.1 either side of MIN_TWIN_HEIGHT (0.6); the jitter moves a share by 0.01 at most.
    assert abs(MIN_TWIN_HEIGHT - 0.6) < 1e-9
    assert searched_persons([person], [short]) == [person]
    assert searched_persons([person], [tall]) == [tall]
    assert searched_persons([person], [short, tall]) == [short, tall]


def test_twins_are_found_by_cover_or_face():
    rng = np.random.default_rng(3)
    adult = _person(rng, (300, 20, 420, 340), 0.9)
    # Cover of the adult's box well above and well below SEARCH_OVERLAP_COVER (0.5).
    inside = _person(rng, (370, 200, 450, 300), 0.4)  # 50 of 80 px wide inside: cover 0.62
    beside = _person(rng, (400, 200, 500, 300), 0.4)  # 20 of 100 px inside: cover 0.2
    around = _person(rng, (250, 0, 470, 360), 0.3)  # holds the whole adult
    # Less than half inside the adult's box, but with the adult's face: the adult again.
    same_face = _person(rng, (330, 20, 530, 120), 0.5, face=(362, 46))
    assert twins(adult, [inside, beside, around, same_face]) == [0, 2, 3]
    assert twins(adult, []) == []


def test_a_frame_the_plain_pass_finds_nobody_in_takes_the_lowered_people():
    rng = np.random.default_rng(4)
    dim = _person(rng, (100, 100, 160, 200), 0.33)
    with SearchDetector(FakeDetector([[]]), FakeDetector([[dim]])) as detector:
        assert detector.detect(FRAME) == [dim]
    # ... and a plain person the lowered pass misses altogether is kept.
    alone = _person(rng, (300, 50, 400, 300), 0.8)
    assert searched_persons([alone], [dim]) == [alone, dim]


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
        assert isinstance(detector, SearchDetector)
    assert made == [0.5, 0.3]
    assert detector.plain._closed and detector.lowered._closed
