"""Which tracks are people: no track from a face alone, a lone limb or a pose on someone's head;
one track per person, its duplicates and upside-down repeats absorbed or rejected."""

from __future__ import annotations

import numpy as np
import pytest

from anonymizer.core.records import FrameDetections
from anonymizer.detect.similarity import box_iou
from anonymizer.track.clip import track_clip, tracked_frames
from anonymizer.track.config import TrackConfig
from anonymizer.track.support import RejectReason, body_cues
from track_scenes import figure_points, person_from, stick_person

N = 30


def _standing(cx, bottom, height) -> tuple[float, float, float, float]:
    return (cx - 0.225 * height, bottom - height, cx + 0.225 * height, bottom)


def _walker(t, x0=120.0, speed=4.0, bottom=420.0, height=240.0):
    return _standing(x0 + speed * t, bottom, height)


def _only(points, keep) -> np.ndarray:
    points = np.array(points, dtype=np.float64)
    hidden = np.ones(len(points), bool)
    hidden[list(keep)] = False
    points[hidden, 2] = 0.0
    return points


def _people(result):
    return [t for t in result.summary.tracks if t.rejected is None and t.observed_frames >= TrackConfig().min_track_frames]


def _written_ids(frames, result) -> set[int]:
    return {p.track_id for f in tracked_frames(frames, result, include_flagged=True) for p in f.persons}


@pytest.mark.parametrize("jitter", [0.0, 1.0])
def test_a_face_alone_or_a_lone_limb_is_no_person(jitter):
    """Beside a walking child: a face alone (say a poster) and an arm reaching in at the frame's
    edge, both detected every frame; the arm's torso and legs guessed beyond the edge."""
    rng = np.random.default_rng(3)
    frames = []
    for t in range(N):
        child = stick_person(_walker(t))
        face = person_from(_only(figure_points(_standing(520, 300, 300)), range(5)), box=(480, 0, 560, 40))
        # All but the left arm lies beyond x = 640, yet MediaPipe is sure of every point.
        arm = person_from(figure_points((560, 150, 810, 370)), box=(560, 150, 640, 370))
        persons = [child, face, arm]
        if jitter:
            persons = [person_from(np.array(p.keypoints) + np.r_[rng.uniform(-jitter, jitter, 2), 0.0], box=p.box) for p in persons]
        frames.append(FrameDetections(frame=t, persons=persons))
    result = track_clip(frames, TrackConfig())
    tracks = result.summary.tracks
    assert len(tracks) == 3
    people = _people(result)
    assert len(people) == 1 and people[0].observed_frames == N
    assert sorted(t.rejected for t in tracks if t.rejected) == [RejectReason.NO_BODY] * 2
    assert _written_ids(frames, result) == {people[0].track_id}


def test_a_small_pose_on_someones_head_is_no_person():
    """A whole stick figure squeezed into a box on a seated mother's face, every frame."""
    frames = []
    for t in range(N):
        mother = _standing(250 + 0.5 * t, 440, 300)
        points = figure_points(mother)
        face = points[:5, :2].mean(0)
        phantom = stick_person((face[0] - 22, face[1] - 30, face[0] + 22, face[1] + 40))
        frames.append(FrameDetections(frame=t, persons=[stick_person(mother), phantom]))
    assert body_cues(np.array(frames[0].persons[1].keypoints), frames[0].persons[1].box, 0.5).supported
    result = track_clip(frames, TrackConfig())
    assert len(result.summary.tracks) == 2
    (phantom,) = [t for t in result.summary.tracks if t.rejected]
    assert phantom.rejected == RejectReason.ON_ANOTHER
    assert len(_people(result)) == 1 and phantom.track_id not in _written_ids(frames, result)


def test_a_child_in_front_of_an_adult_and_a_lying_infant_are_people():
    """What the rules must keep: a small child standing before an adult (inside their box, its face
    below theirs), and an infant lying beside a sitting adult (head level with its hips)."""
    frames = []
    for t in range(N):
        adult = _standing(300, 440, 300)
        child = _standing(300 + t, 450, 150)
        infant = person_from(figure_points((420, 380, 540, 430), turn_deg=90))
        frames.append(FrameDetections(frame=t, persons=[stick_person(adult), stick_person(child), infant]))
    result = track_clip(frames, TrackConfig())
    assert len(_people(result)) == 3 and not any(t.rejected for t in result.summary.tracks)


def test_a_duplicate_track_on_one_person_is_absorbed():
    """The detector returns a child twice, the second an upper-body-only repeat (its box not quite
    the same, so the tracker starts a track for it); for frames 10-14 only the repeat is found."""
    frames = []
    for t in range(N):
        box = _walker(t)
        upper = (box[0], box[1], box[2], box[1] + 0.62 * (box[3] - box[1]))
        points = figure_points(box)
        repeat_points = points.copy()
        repeat_points[11:, 2] = 0.0  # hips and legs unseen
        repeat_points[:, :2] += 1.5
        persons = [stick_person(box), person_from(repeat_points, box=upper, score=0.8)]
        if 10 <= t < 15:
            persons = persons[1:]
        frames.append(FrameDetections(frame=t, persons=persons))
    assert 0.5 < box_iou(np.array([frames[0].persons[0].box]), np.array([frames[0].persons[1].box]))[0, 0] < TrackConfig().birth_max_iou
    result = track_clip(frames, TrackConfig())
    (track,) = result.summary.tracks
    assert track.rejected is None and track.observed_frames == N and track.missing_frames == 0
    per_frame = [len(f.persons) for f in tracked_frames(frames, result, include_flagged=True)]
    assert per_frame == [1] * N  # never two meshes on the child
    assert result.summary.untracked_detections == N - 5  # the repeats beside the child


def test_an_upside_down_repeat_on_a_kneeling_child_is_no_person():
    """A kneeling child half hidden behind a girl is found upright and, in much the same box, as an
    upside-down pose with its legs in the air; the girl stands beside, overlapping them."""
    frames = []
    for t in range(N):
        boy = (300, 250, 390, 420)
        girl = _standing(260 + 0.3 * t, 440, 260)
        upside = person_from(figure_points((302, 248, 392, 418), turn_deg=180))
        frames.append(FrameDetections(frame=t, persons=[stick_person(girl), stick_person(boy), upside]))
    result = track_clip(frames, TrackConfig())
    people = _people(result)
    assert len(people) == 2
    rejected = [t for t in result.summary.tracks if t.rejected]
    assert len(rejected) <= 1 and all(t.rejected == RejectReason.UPSIDE_DOWN_COPY for t in rejected)
    per_frame = [len(f.persons) for f in tracked_frames(frames, result, include_flagged=True)]
    assert max(per_frame) == 2


def test_two_children_overlapping_stay_two():
    """A child beside another, cheek to cheek, overlaps them by IoU 0.58 for the whole clip; their
    faces are apart by more than a face's width, so they are two people, not a duplicate."""
    frames = []
    for t in range(N):
        front = _standing(300 + 0.5 * t, 440, 220)
        behind = _standing(326 + 0.5 * t, 440, 220)
        frames.append(FrameDetections(frame=t, persons=[stick_person(front), stick_person(behind)]))
    assert box_iou(np.array([frames[0].persons[0].box]), np.array([frames[0].persons[1].box]))[0, 0] > 0.5
    result = track_clip(frames, TrackConfig())
    assert len(_people(result)) == 2


def test_a_child_who_stops_behind_someone_keeps_their_track():
    """A child walks behind a standing adult and stops there, hidden for 70 frames (longer than
    the tracker keeps a lost track), then steps out where they stopped: one track, not two. Its
    walking speed, carried over the gap, would put it 1.4 heights further on."""
    frames = []
    for t in range(110):
        persons = [stick_person(_standing(420, 440, 300))]
        x = 200 + 4 * min(t, 25)
        if not 25 <= t < 95:
            persons.append(stick_person(_standing(x, 430, 200)))
        frames.append(FrameDetections(frame=t, persons=persons))
    result = track_clip(frames, TrackConfig())
    assert len(_people(result)) == 2
    (child,) = [t for t in result.summary.tracks if t.median_height_px < 250]
    assert child.merged_fragments == 2 and child.missing_frames == 70


def test_a_ghost_inside_someone_with_their_face_is_absorbed():
    """A seated mother is found again, most frames, as a smaller pose of her upper body and
    arms inside her box, her face on hers (IoU with her box only 0.35): one person."""
    frames = []
    for t in range(N):
        mother = _standing(260 + 0.4 * t, 440, 320)
        points = figure_points(mother)
        ghost_points = figure_points((mother[0] + 10, mother[1], mother[2] - 10, mother[1] + 0.42 * 320 / 0.52))
        ghost_points[:5, :2] = points[:5, :2] + 2.0  # her face
        ghost_box = (*ghost_points[:, :2].min(0), *ghost_points[:, :2].max(0))
        persons = [stick_person(mother)] + ([person_from(ghost_points, box=ghost_box, score=0.7)] if t % 5 else [])
        frames.append(FrameDetections(frame=t, persons=persons))
    iou = box_iou(np.array([frames[1].persons[0].box]), np.array([frames[1].persons[1].box]))[0, 0]
    assert 0.2 < iou < 0.45
    result = track_clip(frames, TrackConfig())
    assert len([t for t in result.summary.tracks if t.rejected is None]) == 1
    assert [len(f.persons) for f in tracked_frames(frames, result, include_flagged=True)] == [1] * N


def test_a_still_image_and_an_upper_body_are_people():
    """One frame (a photograph) of an infant at a table: head, shoulders and a raised arm, no
    hips or legs in view. Still a person: one supported frame is all a still image can have."""
    points = _only(figure_points(_standing(300, 440, 260)), [0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10])
    infant = person_from(points, box=(*points[:11, :2].min(0), *points[:11, :2].max(0)))
    result = track_clip([FrameDetections(frame=0, persons=[infant])], TrackConfig())
    (track,) = result.summary.tracks
    assert track.rejected is None and track.supported_frames == 1
    assert [len(f.persons) for f in tracked_frames([FrameDetections(frame=0, persons=[infant])], result)] == [1]
