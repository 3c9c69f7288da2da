"""The tracking benchmark's scores count what they claim: fragments, false tracks, double meshes."""

from __future__ import annotations


import numpy as np

from anonymizer.core.records import TrackedFrame, TrackedPerson
from anonymizer.track.evaluation import score_clip
from track_scenes import Truth, figure_points, person_from

N = 20


def _box(cx, height=200.0):
    return (cx - 0.225 * height, 400 - height, cx + 0.225 * height, 400)


def _scene():
    """Two children standing still, frame by frame: their truth and their detections."""
    truth, seen = [], []
    for t in range(N):
        people = [Truth(k, figure_points(_box(cx))[:, :2], _box(cx)) for k, cx in enumerate((150.0, 450.0))]
        truth.append(people)
        seen.append([person_from(figure_points(p.box) + np.r_[0.7, -0.4, 0.0], box=p.box) for p in people])
    return truth, seen


def test_one_track_each_scores_perfectly():
    truth, seen = _scene()
    tracked = [TrackedFrame(frame=t, persons=[TrackedPerson(track_id=k, person=p) for k, p in enumerate(s)]) for t, s in enumerate(seen)]
    scores = score_clip(truth, tracked)
    assert scores.mota == 1.0 and scores.idf1 == 1.0 and scores.id_switches == 0
    assert scores.fragments_per_person == {0: 1, 1: 1} and scores.false_tracks == 0 and scores.double_frames == 0
    assert scores.found_share == {0: 1.0, 1: 1.0}


def test_fragments_phantoms_and_double_meshes_are_counted():
    """Child 0 is tracked as 0 then, from frame 10, as 5 (a fragment); a phantom track 7 floats
    where nobody is; from frame 15 a second track 9 lies on child 1 beside its own."""
    truth, seen = _scene()
    phantom = person_from(figure_points(_box(300, 60)), box=_box(300, 60))
    tracked = []
    for t, (first, second) in enumerate(seen):
        persons = [TrackedPerson(track_id=0 if t < 10 else 5, person=first), TrackedPerson(track_id=1, person=second), TrackedPerson(track_id=7, person=phantom)]
        if t >= 15:
            persons.append(TrackedPerson(track_id=9, person=second))
        tracked.append(TrackedFrame(frame=t, persons=persons))
    scores = score_clip(truth, tracked)
    assert scores.fragments_per_person == {0: 2, 1: 1}
    assert scores.false_tracks == 1  # the phantom; track 9 matches child 1, as a double
    assert scores.double_frames == 5 and scores.tracks == 5
    assert scores.found_share == {0: 1.0, 1: 1.0} and scores.mota < 0.5
