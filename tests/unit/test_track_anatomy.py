"""Nobody invented, and nobody real lost to a thing that looks like no one: a pose without a head
(its face a dot on its shoulders, as BlazePose makes of a baseball glove) shows no body, while
people of every size, in profile, bowing, lying or upside down do; a pose of a person's own feet
or face left untracked inside them flags nobody; a raised arm whose elbow the detector's box
leaves a few pixels out still counts."""

from __future__ import annotations

import numpy as np
import pytest

from anonymizer.core.records import FrameDetections
from anonymizer.track.clip import TrackFlag, track_clip, tracked_frames
from anonymizer.track.config import TrackConfig
from anonymizer.track.support import HEAD_MIN_EXTENT, HEAD_MIN_OFFSET, RejectReason, body_cues, has_head
from track_scenes import figure_points, person_from, stick_person

_FACE = slice(0, 5)


def _turned(points: np.ndarray, centre, degrees: float) -> np.ndarray:
    """``points`` turned by ``degrees`` about ``centre`` (image axes)."""
    angle = np.radians(degrees)
    rotation = np.array([[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]])
    out = np.array(points, dtype=np.float64)
    out[:, :2] = (out[:, :2] - centre) @ rotation.T + centre
    return out


def _headless(torso_px: float, turn_deg: float, rng: np.random.Generator, jitter: float) -> np.ndarray:
    """A stick body of ``torso_px`` from shoulders to hips whose five face points cluster within
    0.02 of it, 0.1 of it from the shoulders' midpoint (a baseball glove's pose: 0.09 and 0.12),
    turned by ``turn_deg``, every point jittered by up to ``jitter`` px."""
    height = torso_px / 0.32  # the stick figure's torso is 0.32 of its height
    points = figure_points((300 - 0.225 * height, 400 - height, 300 + 0.225 * height, 400))
    shoulder_mid = points[5:7, :2].mean(0)
    hip_mid = points[11:13, :2].mean(0)
    up = (shoulder_mid - hip_mid) / np.linalg.norm(shoulder_mid - hip_mid)
    dot = shoulder_mid + 0.1 * torso_px * up
    points[_FACE, :2] = dot + rng.uniform(-0.02, 0.02, (5, 2)) * torso_px
    points = _turned(points, points[:, :2].mean(0), turn_deg)
    points[:, :2] += rng.uniform(-jitter, jitter, (len(points), 2))
    return points


def _real(height_px: float, turn_deg: float, rng: np.random.Generator, jitter: float, face: str = "front") -> np.ndarray:
    """A stick person ``height_px`` tall, turned by ``turn_deg`` (lying: 90, 270; upside down:
    180), its face seen from the front, in profile (points closed up to 0.06 of the torso, 0.4
    from the shoulders), bowed (spread 0.3, only 0.12 from the shoulders), or bending down (0.09
    and 0.24: the real person nearest the limits), every point jittered by up to ``jitter`` px."""
    points = figure_points((300 - 0.225 * height_px, 400 - height_px, 300 + 0.225 * height_px, 400))
    torso = 0.32 * height_px
    shoulder_mid = points[5:7, :2].mean(0)
    spread, offset = {"front": (None, None), "profile": (0.06, 0.4), "bowed": (0.3, 0.12), "bending": (0.09, 0.24)}[face]
    if spread is not None:
        unit = np.array([[-0.5, 0.0], [-0.25, -0.1], [0.0, 0.0], [0.25, -0.1], [0.5, 0.0]])  # spread 1 across
        points[_FACE, :2] = shoulder_mid + (0.0, -offset * torso) + unit * spread * torso
    points = _turned(points, points[:, :2].mean(0), turn_deg)
    points[:, :2] += rng.uniform(-jitter, jitter, (len(points), 2))
    return points


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("torso_px", [40.0, 80.0, 160.0])
def test_a_pose_whose_face_is_a_dot_on_its_shoulders_shows_no_body(seed, torso_px):
    rng = np.random.default_rng(seed)
    for turn in (0.0, 90.0, 180.0, 270.0, float(rng.uniform(0, 360))):
        points = _headless(torso_px, turn, rng, jitter=1.0)
        person = person_from(points)
        seen = points[:, 2] >= 0.5
        assert not has_head(points, seen)
        cues = body_cues(points, person.box, 0.5)
        assert not cues.body and not cues.supported


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("height_px", [60.0, 120.0, 240.0, 400.0])
@pytest.mark.parametrize("face", ["front", "profile", "bowed", "bending"])
def test_people_of_any_size_in_profile_bowing_lying_or_upside_down_have_a_head(seed, height_px, face):
    rng = np.random.default_rng(seed)
    for turn in (0.0, 90.0, 180.0, 270.0, float(rng.uniform(0, 360))):
        points = _real(height_px, turn, rng, jitter=1.0, face=face)
        assert has_head(points, points[:, 2] >= 0.5), (turn, face)
        assert body_cues(points, person_from(points).box, 0.5).body


def test_the_limits_lie_between_the_glove_and_the_nearest_real_person():
    """The constants' own claim: the glove (0.092, 0.117) lies under both, the real people nearest
    them (spread 0.065 in profile; 0.093 with 0.23 from the shoulders) over one of them."""
    assert 0.092 < HEAD_MIN_EXTENT < 0.13 and 0.117 < HEAD_MIN_OFFSET < 0.23


@pytest.mark.parametrize("seed", [0, 1])
def test_a_glove_beside_a_crouching_child_is_no_person(seed):
    """A still image and a 30-frame clip: a crouching child and, beside them, a 64 px headless
    pose (a glove) scoring as well. The child is the only track written."""
    rng = np.random.default_rng(seed)
    for n in (1, 30):
        frames = []
        for t in range(n):
            child = stick_person((120 + t, 100, 300 + t, 420))
            glove = person_from(_headless(40.0, 170.0, rng, jitter=1.0) + (-200.0 + t, -60.0, 0.0), score=0.8)
            frames.append(FrameDetections(frame=t, persons=[child, glove]))
        result = track_clip(frames, TrackConfig())
        people = [t for t in result.summary.tracks if t.rejected is None]
        assert len(people) == 1 and people[0].median_height_px > 300
        assert [t.rejected for t in result.summary.tracks if t.rejected] == [RejectReason.NO_BODY]
        assert {p.track_id for f in tracked_frames(frames, result, include_flagged=True) for p in f.persons} == {people[0].track_id}


def _infant_with_ghosts(rng: np.random.Generator, jitter: float, weak_person: bool = False):
    """A still image of an infant lying on its back, seen from above (head up), and what the
    detector finds inside them once they are painted out, scoring under ``birth_score`` so no
    track takes them: an upside-down pose of their feet and a face-sized pose at their shoulder.
    ``weak_person``: also a second child, the right way up, overlapping them, as weakly scored."""
    infant_box = (260.0, 70.0, 360.0, 370.0)
    persons = [stick_person(infant_box, score=0.95)]
    feet = figure_points((312, 260, 352, 365), turn_deg=180)
    face_sized = figure_points((338, 140, 360, 152))
    face_sized[7:11, 2] = face_sized[13:, 2] = 0.1  # a face, shoulders and hips, no limb
    for points, score in ((feet, 0.58), (face_sized, 0.48)):
        points[:, :2] += rng.uniform(-jitter, jitter, (len(points), 2))
        persons.append(person_from(points, score=score))
    if weak_person:
        persons.append(stick_person((300.0, 120.0, 400.0, 380.0), score=0.55))
    return [FrameDetections(frame=0, persons=persons)]


@pytest.mark.parametrize("seed,jitter", [(0, 0.0), (1, 1.0), (2, 2.0)])
def test_poses_of_a_persons_own_feet_or_face_flag_nobody(seed, jitter):
    frames = _infant_with_ghosts(np.random.default_rng(seed), jitter)
    result = track_clip(frames, TrackConfig())
    assert result.assignments[(0, 0)] == (0, frozenset())
    assert [len(f.persons) for f in tracked_frames(frames, result)] == [1]
    assert (0, 1) not in result.assignments and (0, 2) not in result.assignments


@pytest.mark.parametrize("seed", [0, 1])
def test_a_weak_person_overlapping_still_flags(seed):
    """The control: an untracked pose that shows a body the right way up may be someone whose
    keypoints mix with the infant's, and still flags them."""
    frames = _infant_with_ghosts(np.random.default_rng(seed), 1.0, weak_person=True)
    result = track_clip(frames, TrackConfig())
    _, flags = result.assignments[(0, 0)]
    assert TrackFlag.OVERLAP in flags


@pytest.mark.parametrize("beyond", [0.0, 0.005, 0.015, 0.02])
def test_a_raised_arm_whose_elbow_lies_just_beyond_the_box_counts(beyond):
    """A baby seen from the chest up (no hips in view), one hand raised: the elbow sits at the
    frame's edge, ``beyond`` of the box's larger side past its right edge (the detector spans
    its box by presence, the keypoint's confidence is visibility). Still a person."""
    points = figure_points((200, 100, 460, 620))
    points[11:, 2] = 0.0  # hips and legs out of view
    points[7, 2] = 0.0  # the other arm's elbow out of view too
    box = (200.0, 100.0, 460.0, 360.0)
    side = 260.0
    points[8, :2] = (box[2] + beyond * side, 350.0)  # elbow low at the edge, wrist raised
    points[10, :2] = (430.0, 200.0)
    assert body_cues(points, box, 0.5).supported


def test_a_limb_guessed_well_beyond_the_box_does_not_count():
    """The other side of the slack: an elbow 0.06 of the box beyond it (a limb guessed past the
    frame's edge) does not make a body."""
    points = figure_points((200, 100, 460, 620))
    points[11:, 2] = 0.0
    points[[7, 9], 2] = 0.0
    box = (200.0, 100.0, 460.0, 360.0)
    points[8, :2] = (box[2] + 0.06 * 260.0, 350.0)
    points[10, :2] = (box[2] + 0.08 * 260.0, 300.0)
    assert not body_cues(points, box, 0.5).body
