"""No upside-down person: an inverted copy of someone standing is rejected, a flip inside an
upright track is never fitted, and a person upside down for most of the track (a handstand)
is still a person."""

from __future__ import annotations

import numpy as np
import pytest

from anonymizer.core.records import FrameDetections
from anonymizer.track.clip import TrackFlag, track_clip, tracked_frames
from anonymizer.track.config import TrackConfig
from anonymizer.track.support import Orientation, RejectReason, orientation_of
from track_scenes import figure_points, person_from, stick_person

N = 30


def _standing(cx, bottom, height) -> tuple[float, float, float, float]:
    return (cx - 0.225 * height, bottom - height, cx + 0.225 * height, bottom)


def _flipped(points: np.ndarray, box) -> np.ndarray:
    """``points`` mirrored top to bottom within ``box``: the same person, legs in the air."""
    out = np.array(points, dtype=np.float64)
    out[:, 1] = box[1] + box[3] - out[:, 1]
    return out


def _jitter(points: np.ndarray, rng, amplitude: float) -> np.ndarray:
    out = np.array(points, dtype=np.float64)
    out[:, :2] += rng.uniform(-amplitude, amplitude, (len(out), 2))
    return out


def _people(result):
    return [t for t in result.summary.tracks if t.rejected is None and not t.is_fragment]


def _written(frames, result, include_flagged=False):
    return list(tracked_frames(frames, result, include_flagged=include_flagged))


def test_orientation_of_poses():
    upright = figure_points((100, 100, 190, 300))
    seen = upright[:, 2] >= 0.5
    assert orientation_of(upright, seen) == Orientation.UPRIGHT
    assert orientation_of(figure_points((100, 100, 190, 300), turn_deg=180), seen) == Orientation.INVERTED
    assert orientation_of(_flipped(upright, (100, 100, 190, 300)), seen) == Orientation.INVERTED
    # Lying on its side of the image, legs raised or not: no orientation to hold against it.
    assert orientation_of(figure_points((100, 300, 300, 390), turn_deg=90), seen) == Orientation.NONE
    # Bending over to touch the toes: shoulders below the hips, face low, legs still down.
    bent = upright.copy()
    hips = bent[[11, 12], :2].mean(0)
    bent[:11, 1] = hips[1] + (hips[1] - bent[:11, 1]) * 0.5
    assert orientation_of(bent, seen) != Orientation.INVERTED
    # The kneeling boy's copy: shins out of view, knees in the air, face unseen.
    copy = _flipped(upright, (100, 100, 190, 300))
    partial = seen.copy()
    partial[[0, 1, 2, 3, 4, 15, 16, 17, 18, 19, 20, 21, 22]] = False
    assert orientation_of(copy, partial) == Orientation.INVERTED


@pytest.mark.parametrize("face_confidence", [0.9, 0.3])
@pytest.mark.parametrize("seed", [0, 1])
def test_a_flipped_copy_over_a_walking_child_is_rejected(face_confidence, seed):
    """The detector returns a walking child and, in much the same box, the child's own keypoints
    flipped top to bottom (legs in the air), its face sure or unsure; another child stands beside.
    The copy is no person: nothing of it reaches the fit and nobody carries two tracks."""
    rng = np.random.default_rng(seed)
    frames = []
    for t in range(N):
        box = _standing(200 + 3 * t, 430, 240)
        points = _jitter(figure_points(box), rng, 1.0)
        copy = _flipped(points, box)
        copy[:5, 2] = face_confidence
        copy[:, 0] += 18.0  # not quite the same box, so the tracker gives it a track of its own
        frames.append(
            FrameDetections(
                frame=t,
                persons=[person_from(points, box=box), person_from(copy, score=0.8), stick_person(_standing(520, 440, 250))],
            )
        )
    result = track_clip(frames, TrackConfig())
    (copy_track,) = [t for t in result.summary.tracks if t.rejected is not None]
    assert copy_track.rejected == RejectReason.UPSIDE_DOWN_COPY and copy_track.observed_frames >= N - 2
    assert len(_people(result)) == 2
    assert max(len(f.persons) for f in _written(frames, result, include_flagged=True)) == 2
    assert copy_track.track_id not in {p.track_id for f in _written(frames, result, include_flagged=True) for p in f.persons}


@pytest.mark.parametrize("jitter", [0.0, 1.0])
def test_a_child_doing_a_handstand_is_a_person(jitter):
    """A child upside down for the whole clip (a handstand), apart from an adult standing: a person,
    every frame fitted, none flagged upside down."""
    rng = np.random.default_rng(5)
    frames = []
    for t in range(N):
        child = _jitter(figure_points((150 + t, 230, 230 + t, 420), turn_deg=180), rng, jitter)
        adult = stick_person(_standing(480, 440, 320))
        frames.append(FrameDetections(frame=t, persons=[person_from(child), adult]))
    result = track_clip(frames, TrackConfig())
    people = _people(result)
    assert len(people) == 2 and not any(t.rejected for t in result.summary.tracks)
    (child,) = [t for t in people if t.median_height_px < 250]
    assert child.good_frames == N and child.supported_frames == N
    assert sum(p.track_id == child.track_id for f in _written(frames, result) for p in f.persons) == N


def test_a_flip_inside_an_upright_track_is_not_fitted():
    """A walking child's pose comes out flipped top to bottom, in its own box, in frames 10-13:
    one track, and those frames flagged upside down and kept from the fit."""
    frames = []
    for t in range(N):
        box = _standing(150 + 4 * t, 430, 240)
        points = figure_points(box)
        if 10 <= t < 14:
            points = _flipped(points, box)
        frames.append(FrameDetections(frame=t, persons=[person_from(points, box=box)]))
    result = track_clip(frames, TrackConfig())
    (track,) = result.summary.tracks
    assert track.rejected is None and track.observed_frames == N
    flipped = {f.frame for f in track.flagged if TrackFlag.UPSIDE_DOWN in f.reasons}
    assert flipped == {10, 11, 12, 13}
    assert [f.frame for f in _written(frames, result) if f.persons] == [t for t in range(N) if not 10 <= t < 14]


def test_an_infant_held_head_down_by_an_adult_is_a_person():
    """An adult holds an infant head down against their chest for the whole clip: the infant's
    box lies inside the adult's, at about 0.4 of their height. Both are people, neither flagged
    upside down: a copy of the adult would be the adult's size."""
    frames = []
    for t in range(N):
        adult = _standing(320 + 0.5 * t, 450, 320)
        infant = figure_points((adult[0] + 30, adult[1] + 90, adult[2] - 30, adult[1] + 220), turn_deg=180)
        frames.append(FrameDetections(frame=t, persons=[stick_person(adult), person_from(infant, score=0.8)]))
    result = track_clip(frames, TrackConfig())
    tracks = result.summary.tracks
    assert len(tracks) == 2 and not any(t.rejected for t in tracks)
    (held,) = [t for t in tracks if t.median_height_px < 200]
    assert held.observed_frames == N and held.supported_frames == N
    # Kept from the fit only as overlapping people are (their keypoints may mix), not as a flip.
    assert not any(TrackFlag.UPSIDE_DOWN in f.reasons for t in tracks for f in t.flagged)
