"""A confirmed child's search tracks the clip with the plain thresholds first and only adds to
that (:func:`anonymizer.track.clip.track_clip`): the people the plain search tracks keep their
tracks, weak detections around them neither take their frames nor flag them, a frame a person
was missed in is filled from a weak detection where they were, and a child nobody found is
tracked with the lower thresholds."""

from __future__ import annotations

import numpy as np
import pytest

from anonymizer.core.records import FrameDetections, Person2D
from anonymizer.track.clip import TrackFlag, track_clip, tracked_frames
from anonymizer.track.config import TrackConfig
from anonymizer.track.evaluation import score_clip
from anonymizer.track.roles import ClipOverrides, confirms_child
from track_scenes import Truth, figure_points, person_from, stick_person

N = 30
MOTHER = (400.0, 60.0, 560.0, 440.0)


def _jittered(person: Person2D, rng: np.random.Generator, jitter: float) -> Person2D:
    points = np.array(person.keypoints)
    points[:, :2] += rng.uniform(-jitter, jitter, (len(points), 2))
    return person_from(points, box=person.box, score=person.score)


def _toddler_box(t: int) -> tuple[float, float, float, float]:
    return (200.0 + 2 * t, 240.0, 300.0 + 2 * t, 440.0)


def _mother_and_toddler(seed: int, jitter: float, weak_gap: bool = False, weak_infant: bool = False):
    """A mother and a toddler, both well seen, with what a lowered detector threshold adds: a
    hand-sized pose on the mother's arm, a crumpled paper between the two people, and a pose
    of the mother's outline shifted half a box aside (each scoring low). ``weak_gap``: frames
    12-15 of the toddler score only 0.15 (below the plain ``min_score``); ``weak_infant``: a
    weakly seen infant lies on the mat at the left."""
    rng = np.random.default_rng(seed)
    frames, truth = [], []
    for t in range(N):
        toddler_box = _toddler_box(t)
        weak = weak_gap and 12 <= t <= 15
        persons = [
            _jittered(stick_person(MOTHER), rng, jitter),
            _jittered(stick_person(toddler_box, score=0.15 if weak else 0.9, confidence=0.4 if weak else 0.9), rng, jitter),
            # A hand on the mother's arm, a paper near the toddler, the mother's outline half aside.
            _jittered(stick_person((500.0, 200.0, 540.0, 260.0), score=0.42, confidence=0.45), rng, jitter),
            _jittered(stick_person((320.0 + 3 * (t % 4), 300.0, 380.0, 360.0), score=0.38, confidence=0.35), rng, jitter),
            _jittered(stick_person((330.0, 80.0, 470.0, 430.0), score=0.4, confidence=0.4), rng, jitter),
        ]
        row = [Truth(0, np.array(stick_person(MOTHER).keypoints)[:, :2], MOTHER), Truth(1, np.array(stick_person(toddler_box).keypoints)[:, :2], toddler_box)]
        if weak_infant:
            infant = figure_points((20 + 0.5 * t, 380, 160 + 0.5 * t, 440), confidence=0.4, turn_deg=90)
            infant[:, :2] += rng.uniform(-jitter, jitter, (len(infant), 2))
            persons.append(person_from(infant, score=0.45))
            row.append(Truth(2, infant[:, :2], (*infant[:, :2].min(0), *infant[:, :2].max(0))))
        frames.append(FrameDetections(frame=t, persons=persons))
        truth.append(row)
    return frames, truth


def _people(result):
    return [t for t in result.summary.tracks if t.rejected is None and not t.is_fragment]


def _scores(frames, truth, config):
    return score_clip(truth, list(tracked_frames(frames, track_clip(frames, config), include_flagged=True)))


def test_the_plain_and_search_configs_round_trip():
    search = TrackConfig().for_confirmed_child()
    assert search.plain_thresholds is not None and search.plain() == TrackConfig()
    assert TrackConfig().plain() == TrackConfig()
    assert search.for_confirmed_child().plain() == TrackConfig()


@pytest.mark.parametrize("seed,jitter", [(0, 0.0), (1, 1.0), (2, 1.5)])
def test_weak_detections_around_people_change_nothing_of_theirs(seed, jitter):
    frames, truth = _mother_and_toddler(seed, jitter)
    plain, search = track_clip(frames, TrackConfig()), track_clip(frames, TrackConfig().for_confirmed_child())
    # The plain search tracks both, the weak poses overlapping them flagging some frames ...
    people = [t for t in plain.summary.tracks if t.rejected is None]
    assert [(t.first_frame, t.last_frame, t.observed_frames) for t in people] == [(0, N - 1, N), (0, N - 1, N)]
    assert sum(t.good_frames for t in people) < 2 * N
    # ... the search the same two, every frame good: an untracked weak pose flags nobody.
    assert [(t.first_frame, t.last_frame, t.good_frames, t.merged_fragments) for t in _people(search)] == [(0, N - 1, N, 1), (0, N - 1, N, 1)]
    for key in [(f.frame, i) for f in frames for i in (0, 1)]:
        assert search.assignments[key][0] == plain.assignments[key][0]
    scores = _scores(frames, truth, TrackConfig().for_confirmed_child())
    assert scores.false_tracks == 0 and scores.double_frames == 0 and scores.id_switches == 0
    assert scores.fragments_per_person == {0: 1, 1: 1}


@pytest.mark.parametrize("seed,jitter", [(3, 0.0), (4, 1.0), (5, 1.5)])
def test_a_frame_the_plain_search_missed_is_filled_where_the_person_was(seed, jitter):
    frames, truth = _mother_and_toddler(seed, jitter, weak_gap=True)
    plain = [t for t in _people(track_clip(frames, TrackConfig())) if t.first_frame == 0 and t.median_height_px < 300]
    search = track_clip(frames, TrackConfig().for_confirmed_child())
    toddler = [t for t in _people(search) if t.median_height_px < 300]
    assert len(plain) == 1 and plain[0].missing_frames == 4
    assert len(toddler) == 1 and toddler[0].missing_frames == 0 and toddler[0].observed_frames == N
    # The filled frames are weak: kept out of the fit, but the person is one track through them.
    filled = {f.frame: f.reasons for f in toddler[0].flagged}
    assert set(filled) == {12, 13, 14, 15} and all(TrackFlag.LOW_SCORE in r for r in filled.values())
    scores = _scores(frames, truth, TrackConfig().for_confirmed_child())
    assert scores.false_tracks == 0 and scores.double_frames == 0 and scores.fragments_per_person == {0: 1, 1: 1}


@pytest.mark.parametrize("seed,jitter", [(6, 0.0), (7, 1.0), (8, 1.5)])
def test_a_weak_infant_nobody_found_is_added_beside_the_people(seed, jitter):
    frames, truth = _mother_and_toddler(seed, jitter, weak_infant=True)
    plain = _scores(frames, truth, TrackConfig())
    search = _scores(frames, truth, TrackConfig().for_confirmed_child())
    assert plain.found_share[2] == 0.0
    assert search.found_share == {0: 1.0, 1: 1.0, 2: 1.0}
    for scores in (plain, search):
        assert scores.false_tracks == 0 and scores.double_frames == 0 and scores.id_switches == 0


def test_a_child_present_override_confirms_a_child():
    assert confirms_child(None, ClipOverrides(child_present=True))
    assert not confirms_child(None, ClipOverrides())


def _with_extra(seed: int, jitter: float, extra):
    """The mother and toddler clip with ``extra(t)`` (a detection or None) added to each frame."""
    frames, truth = _mother_and_toddler(seed, jitter)
    return [FrameDetections(frame=f.frame, persons=[*f.persons, *([extra(f.frame)] if extra(f.frame) else [])]) for f in frames], truth


def _faceless(person: Person2D, keep: bool) -> Person2D:
    """``person`` with its limbs' keypoints unseen unless ``keep``: no body in that frame."""
    points = np.array(person.keypoints)
    if not keep:
        points[5:, 2] = 0.0
    return person_from(points, box=person.box, score=person.score)


@pytest.mark.parametrize("seed,jitter", [(9, 0.0), (10, 1.0), (11, 1.5)])
def test_the_search_rejects_what_is_too_small_or_seldom_a_body(seed, jitter, monkeypatch):
    import anonymizer.track.clip as clip

    # A wall pattern posing as a tiny person (42 px beside a 380 px mother, 0.11 of her), well
    # scored: the plain thresholds track it, the search rejects it.
    tiny, _ = _with_extra(seed, jitter, lambda t: stick_person((40.0 + t, 20.0, 58.0 + t, 62.0), score=0.8) if 5 <= t < 20 else None)
    assert [t.rejected for t in track_clip(tiny, TrackConfig()).summary.tracks if t.median_height_px < 50] == [None]
    search = track_clip(tiny, TrackConfig().for_confirmed_child())
    assert len(_people(search)) == 2
    assert [t.rejected.value for t in search.summary.tracks if t.median_height_px < 50] == ["search_too_small"]
    # A weak pose far from everyone, showing a body in a third of its frames: the plain share
    # (a quarter) would keep it, the search's (a half) does not.
    seldom, _ = _with_extra(
        seed, jitter, lambda t: _faceless(stick_person((20.0, 150.0, 110.0, 350.0), score=0.45, confidence=0.45), t % 3 == 0) if t < 24 else None
    )
    assert len(_people(track_clip(seldom, TrackConfig().for_confirmed_child()))) == 2
    monkeypatch.setattr(clip, "SEARCH_MIN_SUPPORTED_SHARE", 0.25)
    assert len(_people(track_clip(seldom, TrackConfig().for_confirmed_child()))) == 3


@pytest.mark.parametrize("seed,jitter", [(12, 0.0), (13, 1.0), (14, 1.5)])
def test_a_small_far_child_beside_the_mother_is_kept(seed, jitter):
    # A child far behind (80 px, 0.21 of the mother), seen weakly: the search adds them.
    frames, truth = _with_extra(seed, jitter, lambda t: stick_person((60.0 + t, 120.0, 90.0 + t, 200.0), score=0.45, confidence=0.45))
    for t, row in enumerate(truth):
        box = (60.0 + t, 120.0, 90.0 + t, 200.0)
        row.append(Truth(2, np.array(stick_person(box).keypoints)[:, :2], box))
    search = _scores(frames, truth, TrackConfig().for_confirmed_child())
    assert search.found_share == {0: 1.0, 1: 1.0, 2: 1.0}
    assert search.false_tracks == 0 and search.double_frames == 0 and search.fragments_per_person == {0: 1, 1: 1, 2: 1}
