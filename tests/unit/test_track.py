"""The tracker keeps identities through a crossing-free sequence and across short gaps."""

from __future__ import annotations

import numpy as np

from anonymizer.core.records import FrameDetections, Person2D
from anonymizer.track.config import TrackConfig
from anonymizer.track.hungarian import box_iou, track_detections


def _person(cx, cy, size=100.0):
    kps = [(cx + np.cos(k) * size / 3, cy + np.sin(k) * size / 2, 0.9) for k in range(23)]
    return Person2D(box=(cx - size / 3, cy - size / 2, cx + size / 3, cy + size / 2), score=0.9, keypoints=kps)


def test_box_iou():
    a = np.array([[0, 0, 10, 10]], dtype=float)
    b = np.array([[0, 0, 10, 10], [5, 0, 15, 10], [20, 20, 30, 30]], dtype=float)
    assert np.allclose(box_iou(a, b), [[1.0, 50 / 150, 0.0]])


def test_two_people_keep_their_ids_and_survive_a_gap():
    frames = []
    for t in range(20):
        persons = [_person(100 + 3 * t, 200), _person(400 - 2 * t, 220)]
        if 8 <= t <= 10:
            persons = persons[1:]  # the first person is missed for three frames
        frames.append(FrameDetections(frame=t, persons=persons[::-1] if t % 2 else persons))
    tracked = list(track_detections(frames, TrackConfig()))
    ids_by_side = {"left": set(), "right": set()}
    for frame in tracked:
        for p in frame.persons:
            side = "left" if p.person.box[0] < 250 else "right"
            ids_by_side[side].add(p.track_id)
    assert len(ids_by_side["left"]) == 1 and len(ids_by_side["right"]) == 1
    assert ids_by_side["left"] != ids_by_side["right"]


def test_low_score_detections_are_ignored():
    weak = _person(100, 100).model_copy(update={"score": 0.1})
    tracked = list(track_detections([FrameDetections(frame=0, persons=[weak])], TrackConfig(min_score=0.3)))
    assert tracked[0].persons == []
