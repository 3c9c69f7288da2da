"""The tracker: identities through crossings and gaps, birth and death, fragment merging, flags."""

from __future__ import annotations

import numpy as np
import pytest

from anonymizer.core.records import FrameDetections, Person2D
from anonymizer.detect.similarity import box_iou, oks
from anonymizer.track.bytetrack import OnlineTracker
from anonymizer.track.clip import TrackFlag, track_clip, tracked_frames
from anonymizer.track.config import TrackConfig
from anonymizer.track.fragments import merge_fragments
from track_scenes import stick_person

def _person(cx, cy, height=200.0, score=0.9, confidence=0.9) -> Person2D:
    width = 0.45 * height
    x0, y0 = cx - width / 2, cy - height / 2
    return stick_person((x0, y0, x0 + width, y0 + height), score, confidence)


def _ids_by_truth(frames, truth_of):
    """{truth label: set of track ids given to it} from tracked frames and a labeller."""
    seen: dict[str, set[int]] = {}
    for frame in frames:
        for tracked in frame.persons:
            seen.setdefault(truth_of(frame.frame, tracked.person), set()).add(tracked.track_id)
    return seen


def test_box_iou_and_oks():
    a = np.array([[0, 0, 10, 10]], dtype=float)
    b = np.array([[0, 0, 10, 10], [5, 0, 15, 10], [20, 20, 30, 30]], dtype=float)
    assert np.allclose(box_iou(a, b), [[1.0, 50 / 150, 0.0]])
    p, q = _person(100, 100), _person(100, 104)
    far = _person(300, 100)
    area = np.array([90.0 * 200.0])
    sims = oks(np.array([p.keypoints]), np.array([p.keypoints, q.keypoints, far.keypoints]), area)[0]
    assert sims[0] == pytest.approx(1.0) and 0.5 < sims[1] < 1.0 and sims[2] < 1e-3
    hidden = p.model_copy(update={"keypoints": [(x, y, 0.0) for x, y, _ in p.keypoints]})
    assert oks(np.array([p.keypoints]), np.array([hidden.keypoints]), area)[0, 0] == 0.0


def test_two_people_keep_their_ids_and_survive_a_gap():
    frames = []
    for t in range(40):
        persons = [_person(100 + 3 * t, 200), _person(500 - 2 * t, 220)]
        if 8 <= t <= 17:
            persons = persons[1:]  # the first person is missed for ten frames
        frames.append(FrameDetections(frame=t, persons=persons[::-1] if t % 2 else persons))
    result = track_clip(frames, TrackConfig())
    ids = _ids_by_truth(tracked_frames(frames, result), lambda f, p: "left" if p.box[0] < 300 - 0.5 * f else "right")
    assert len(ids["left"]) == 1 and len(ids["right"]) == 1 and ids["left"] != ids["right"]
    (left,) = [t for t in result.summary.tracks if t.track_id in ids["left"]]
    assert left.missing_frames == 10 and left.merged_fragments == 1


def test_crossing_with_occlusion_keeps_identities():
    """Two children walk towards each other; at the crossing only the front one is seen."""
    frames = []
    for t in range(60):
        a = _person(100 + 8 * t, 240, height=180)  # walks right, in front
        b = _person(580 - 8 * t, 230, height=160)  # walks left, behind
        persons = [a, b]
        if abs((100 + 8 * t) - (580 - 8 * t)) < 70:
            persons = [a]  # b is hidden behind a
        frames.append(FrameDetections(frame=t, persons=persons))
    result = track_clip(frames, TrackConfig())
    ids = _ids_by_truth(tracked_frames(frames, result, include_flagged=True), lambda f, p: "a" if abs(p.box[3] - p.box[1] - 180) < 1 else "b")
    assert len(ids["a"]) == 1 and len(ids["b"]) == 1 and ids["a"] != ids["b"]


def test_a_gap_longer_than_the_tracker_keeps_is_merged_after():
    config = TrackConfig(max_gap_frames=5)
    frames = []
    for t in range(60):
        persons = [] if 20 <= t < 40 else [_person(100 + 4 * t, 240)]
        frames.append(FrameDetections(frame=t, persons=persons))
    result = track_clip(frames, config)
    (track,) = result.summary.tracks
    assert track.merged_fragments == 2 and track.missing_frames == 20
    # Without merging the two halves would be two tracks: the online tracker alone splits them.
    tracker = OnlineTracker(config)
    for frame in frames:
        tracker.update(frame)
    assert len(tracker.finish()) == 2


def test_someone_else_appearing_later_is_not_merged():
    config = TrackConfig(max_gap_frames=5)
    frames = []
    for t in range(60):
        persons = [_person(100 + 4 * t, 240)] if t < 20 else []
        if t >= 30:
            persons = [_person(600 - 4 * (t - 30), 240, height=120)]  # elsewhere, smaller, walking back
        frames.append(FrameDetections(frame=t, persons=persons))
    result = track_clip(frames, config)
    assert len(result.summary.tracks) == 2
    assert {t.first_frame for t in result.summary.tracks} == {0, 30}


def test_merge_fragments_picks_the_continuation():
    config = TrackConfig()
    tracker = OnlineTracker(TrackConfig(max_gap_frames=2))
    for t in range(50):
        persons = []
        if t < 15 or t >= 25:
            persons.append(_person(100 + 5 * t, 240))
        if t >= 25:
            persons.append(_person(100 + 5 * 15, 240 + 150, height=150))  # a bystander appears near where the first vanished
        tracker.update(FrameDetections(frame=t, persons=persons))
    raw = {t.track_id: t.observations for t in tracker.finish()}
    assert len(raw) == 3
    root = merge_fragments(raw, config)
    first = min(raw, key=lambda r: raw[r][0].frame)
    walker_later = next(r for r in raw if r != first and abs(raw[r][0].box[3] - raw[r][0].box[1] - 200) < 1)
    bystander = next(r for r in raw if r not in (first, walker_later))
    assert root[walker_later] == first and root[bystander] == bystander


def test_birth_needs_consecutive_frames_and_a_high_score():
    frames = [FrameDetections(frame=0, persons=[_person(300, 240), _person(100, 100, score=0.55)])]
    frames += [FrameDetections(frame=t, persons=[_person(300, 240)]) for t in range(1, 10)]
    result = track_clip(frames, TrackConfig(birth_score=0.6))
    assert len(result.summary.tracks) == 1
    assert result.summary.untracked_detections == 1 and result.summary.untracked_frames == [0]
    flicker = [FrameDetections(frame=t, persons=[_person(300, 240)] + ([_person(50, 50, height=60)] if t == 3 else [])) for t in range(10)]
    result = track_clip(flicker, TrackConfig(birth_frames=2))
    fragments = [t for t in result.summary.tracks if t.is_fragment]
    assert len(fragments) == 1 and fragments[0].observed_frames == 1


def test_low_score_detections_are_ignored_or_flagged():
    weak = _person(100, 100, score=0.1)
    result = track_clip([FrameDetections(frame=0, persons=[weak])], TrackConfig(min_score=0.2))
    assert result.summary.tracks == [] and result.summary.ignored_detections == 1
    frames = [FrameDetections(frame=t, persons=[_person(100 + t, 240, score=0.3 if t == 5 else 0.9)]) for t in range(10)]
    result = track_clip(frames, TrackConfig())
    (track,) = result.summary.tracks
    assert [(f.frame, f.reasons) for f in track.flagged] == [(5, [TrackFlag.LOW_SCORE])]
    written = list(tracked_frames(frames, result))
    assert [len(f.persons) for f in written] == [1] * 5 + [0] + [1] * 4
    assert len(list(tracked_frames(frames, result, include_flagged=True))[5].persons) == 1


def test_few_keypoints_and_overlap_are_flagged():
    frames = []
    for t in range(12):
        a = _person(200 + 5 * t, 240, confidence=0.2 if t == 3 else 0.9)
        b = _person(340 - 5 * t, 240)
        frames.append(FrameDetections(frame=t, persons=[a, b]))
    result = track_clip(frames, TrackConfig(flag_overlap_iou=0.2))
    reasons = {(f.frame, r) for track in result.summary.tracks for f in track.flagged for r in f.reasons}
    assert (3, TrackFlag.FEW_KEYPOINTS) in reasons
    overlapping = {f for f, r in reasons if r == TrackFlag.OVERLAP}
    expected = {t for t in range(12) if box_iou(np.array([frames[t].persons[0].box]), np.array([frames[t].persons[1].box]))[0, 0] >= 0.2}
    assert expected and overlapping == expected


def test_config_rejects_inverted_thresholds():
    with pytest.raises(ValueError):
        TrackConfig(min_score=0.6, high_score=0.5)
    with pytest.raises(ValueError):
        TrackConfig(colour="red")
