"""People overlapping: which observations are flagged, who may start a track, and how the
detector keeps one person's face off another's body (the causes of identity switches)."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np

from anonymizer.core.records import FrameDetections, Person2D
from anonymizer.detect.config import MediaPipeConfig
from anonymizer.detect.mediapipe_tasks import MASK_VALUE, MediaPipePoseDetector, _Candidate, _keep_only
from anonymizer.detect.similarity import box_cover, box_iou, face_distance
from anonymizer.track.bytetrack import OnlineTracker, overlapping
from anonymizer.track.clip import TrackFlag, track_clip
from anonymizer.track.config import TrackConfig
from track_scenes import stick_person

def _person(box, score=0.9) -> Person2D:
    return stick_person(box, score)


def _standing(cx, bottom, height) -> tuple[float, float, float, float]:
    return (cx - 0.225 * height, bottom - height, cx + 0.225 * height, bottom)


def test_box_cover_and_face_distance():
    a = np.array([[0, 0, 10, 10], [2, 2, 4, 4]], dtype=float)
    b = np.array([[0, 0, 20, 20], [5, 0, 15, 10]], dtype=float)
    assert np.allclose(box_cover(a, b), [[1.0, 0.5], [1.0, 0.0]])
    p = _person((0, 0, 90, 200))
    lifted = np.array(p.keypoints)
    lifted[:5, 1] -= 30
    assert face_distance(p.keypoints, p.keypoints) == 0.0 and np.isclose(face_distance(p.keypoints, lifted), 30.0)


def test_a_child_in_front_of_an_adult_is_flagged_though_their_iou_is_low():
    """A child wholly inside an adult's box overlaps them by IoU 0.3: still their keypoints mix."""
    adult, child = _person(_standing(300, 420, 240)), _person(_standing(310, 430, 130))
    assert box_iou(np.array([adult.box]), np.array([child.box]))[0, 0] < TrackConfig().flag_overlap_iou
    assert overlapping([adult, child], TrackConfig()) == {0, 1}
    frames = [FrameDetections(frame=t, persons=[adult, child]) for t in range(5)]
    result = track_clip(frames, TrackConfig())
    assert all(TrackFlag.OVERLAP in flags for (frame, _), (_, flags) in result.assignments.items() if frame >= 1)


def test_a_half_hidden_child_is_flagged_where_the_tracks_overlap():
    """Behind another child, a child's detection boxes only the half that shows, clear of the one
    in front; the tracks, which know how wide each child is, still see them overlap."""
    frames = []
    for t in range(20):
        front = _person(_standing(100 + 8 * t, 400, 200))
        behind_box = _standing(420 - 8 * t, 380, 180)
        if t >= 18:  # only the part right of the child in front shows
            behind_box = (max(behind_box[0], front.box[2] - 5), *behind_box[1:])
        frames.append(FrameDetections(frame=t, persons=[front, _person(behind_box)]))
    last = frames[-1].persons
    assert not overlapping(last, TrackConfig())  # the detections alone do not overlap
    result = track_clip(frames, TrackConfig())
    flags = {key: flags for key, (_, flags) in result.assignments.items()}
    assert len({track for track, _ in result.assignments.values()}) == 2
    assert all(TrackFlag.OVERLAP in flags[(t, i)] for t in (18, 19) for i in (0, 1))
    assert not any(TrackFlag.OVERLAP in flags[(t, i)] for t in range(1, 10) for i in (0, 1))


def test_a_face_of_its_own_starts_a_track_where_a_repeat_would_not():
    """An adult behind a child is found as the adult's face on the child's legs, in much the same
    box: someone else, who gets a track; a repeat with the child's own face does not."""
    child = _person(_standing(300, 400, 180))
    joined_points = np.array(child.keypoints)
    joined_points[:5, 1] -= 45  # the adult's face, above the child's
    joined = Person2D(box=(child.box[0], child.box[1] - 45, child.box[2], child.box[3]), score=0.9, keypoints=[tuple(p) for p in joined_points])
    repeat = Person2D(box=child.box, score=0.9, keypoints=[(x + 2, y + 2, c) for x, y, c in child.keypoints])
    config = TrackConfig()
    assert box_iou(np.array([child.box]), np.array([joined.box, repeat.box]))[0].min() >= config.birth_max_iou
    tracker = OnlineTracker(config)
    tracker.update(FrameDetections(frame=0, persons=[child]))
    ids = [tracker.update(FrameDetections(frame=t, persons=[child, joined, repeat])) for t in range(1, 6)]
    assert all(i[0] == ids[0][0] for i in ids)
    assert ids[-1][1] is not None and ids[-1][1] != ids[0][0]
    assert all(i[2] is None for i in ids)


def test_a_follow_crop_shows_only_the_followed_persons_surroundings():
    crop = np.zeros((100, 120, 3), np.uint8)
    kept = _keep_only(crop, (50.0, 40.0, 70.0, 90.0), (10, 20), 0.1)  # grown by 5 px, in crop pixels (35-65, 15-75)
    shown = kept[..., 0] == 0
    assert shown[15:75, 35:65].all() and shown.sum() == 60 * 30
    assert (kept[~shown] == MASK_VALUE).all() and (crop == 0).all()


def _candidate(box, lift_face=0.0) -> _Candidate:
    points = np.array(_person(box).keypoints)
    points[:5, 1] -= lift_face
    return _Candidate(points, tuple(map(float, box)), 0.9, False)


def test_a_follow_crop_takes_no_pose_closer_to_someone_else():
    """Previous frame: a child and, behind, an adult. A pose in the child's crop that is mostly the
    adult's (their face and trunk) is the adult's, not the child's."""
    child, adult = _candidate(_standing(300, 420, 200)), _candidate(_standing(330, 370, 210))
    detector = SimpleNamespace(_previous=[child, adult])
    closest = MediaPipePoseDetector._closest_previous
    assert closest(detector, _candidate(_standing(302, 421, 200))) is child
    mixed = _candidate(_standing(330, 370, 210))
    mixed.points[13:, :2] = child.points[13:, :2]  # the adult's face, arms and trunk on the child's legs
    assert closest(detector, mixed) is adult


def test_a_ghost_inside_a_painted_out_person_is_a_duplicate():
    """A later pass sees a painted-out person again as a smaller pose inside their box, their face
    on theirs; a child standing in front of the same adult, face apart, is someone else."""
    detector = SimpleNamespace(config=MediaPipeConfig())
    adult = _candidate(_standing(300, 420, 280))
    ghost = _candidate((adult.box[0] + 25, adult.box[1] + 5, adult.box[2] - 25, adult.box[3] - 10))
    ghost.score = 0.95
    child = _candidate(_standing(300, 425, 150))
    assert box_iou(np.array([ghost.box]), np.array([adult.box]))[0, 0] < 0.6  # not caught as a mirrored repeat
    kept = [adult]
    assert MediaPipePoseDetector._duplicate(detector, ghost, kept) and len(kept) == 1 and kept[0] is adult
    assert not MediaPipePoseDetector._duplicate(detector, child, kept)
