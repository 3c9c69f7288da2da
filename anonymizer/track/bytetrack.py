"""Online association in the manner of ByteTrack, on boxes and keypoints, with birth and death.

What comes from a kept library: the constant-velocity Kalman filter on (centre x, centre y,
aspect, height) and the thresholded Hungarian assignment are supervision's
(``supervision.tracker.byte_tracker``, pinned at 0.30.9). What is owned here, because
``supervision.ByteTrack`` lacks it: it matches on IoU alone and hands back tracker ids by
re-matching its output boxes to the input by IoU, which can swap the ids of two overlapping
children; it has no keypoint similarity, no per-detection record of how a match was made, no
tentative-track record and no way to keep a lost track's identity for post-hoc merging.

Each frame (see :class:`~anonymizer.track.config.TrackConfig` for the thresholds):

1. every live track is predicted one frame on (lost tracks keep their velocity but not their
   growth, as ByteTrack does);
2. high-score detections are matched to confirmed and lost tracks (a lost track matched again
   keeps its id: short-gap re-association);
3. low-score detections are matched to the confirmed tracks still unmatched;
4. the remaining high-score detections are matched to tentative tracks;
5. unmatched detections of at least ``birth_score`` start tentative tracks, best first, except
   one overlapping a detection already taken by ``birth_max_iou``; a tentative track
   missing a frame ends as a fragment; a confirmed one becomes lost, and ends after
   ``max_gap_frames``.

A detection overlapping another person's moves its track's filter only a fifth of the way and
leaves its velocity and keypoints as they were: in a crossing BlazePose may join one child's upper
body to the other's legs, and the tracks should leave the crossing as they entered it.

Similarity = ``iou_weight * IoU(predicted box, box) + (1 - iou_weight) * OKS(keypoints moved by
the prediction, keypoints)``; a pair whose box centre moves more than ``max_shift`` box heights
is never matched.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from enum import Enum

import numpy as np

from anonymizer.core.records import FrameDetections, Person2D
from anonymizer.detect.similarity import box_cover, box_iou, face_distance, oks
from anonymizer.track.config import TrackConfig
from anonymizer.track.observation import MatchStage, Observation
from anonymizer.track.support import body_cues

logger = logging.getLogger(__name__)

_BLOCKED = 1e6  # cost of a forbidden pair
# Share of the Kalman correction applied for a detection that overlaps another person's.
CROWDED_GAIN = 0.2
# Two detections overlap when this share of one's box lies inside the other's (for people of one
# size, IoU 0.4 is about a share of 0.57).
OVERLAP_MIN_COVER = 0.35
# Two faces this far apart (share of the taller person's box height), more than a head's height,
# are two people's.
FACES_APART = 0.15


class TrackState(str, Enum):
    TENTATIVE = "tentative"
    CONFIRMED = "confirmed"
    LOST = "lost"
    ENDED = "ended"


def _xyah(box: np.ndarray) -> np.ndarray:
    width, height = box[2] - box[0], max(box[3] - box[1], 1e-6)
    return np.array([(box[0] + box[2]) / 2, (box[1] + box[3]) / 2, width / height, height], dtype=np.float64)


def _box(xyah: np.ndarray) -> np.ndarray:
    cx, cy, aspect, height = xyah[:4]
    width = aspect * height
    return np.array([cx - width / 2, cy - height / 2, cx + width / 2, cy + height / 2])


@dataclass
class _Track:
    track_id: int
    mean: np.ndarray  # (8,) x, y, a, h and their velocities
    covariance: np.ndarray  # (8, 8)
    keypoints: np.ndarray  # (23, 3) of the last observation
    last_box: np.ndarray  # (4,)
    last_frame: int
    state: TrackState
    hits: int = 1
    observations: list[Observation] = field(default_factory=list)

    def predicted_box(self) -> np.ndarray:
        return _box(self.mean)

    def predicted_keypoints(self) -> np.ndarray:
        """Last keypoints moved with the box and scaled with its height."""
        last = _xyah(self.last_box)
        scale = self.mean[3] / max(last[3], 1e-6)
        points = self.keypoints.copy()
        points[:, :2] = (points[:, :2] - last[:2]) * scale + self.mean[:2]
        return points


def _faces_apart(a: Person2D, b: Person2D) -> bool:
    """Whether two detections' faces (the mean of their face keypoints) lie more than
    :data:`FACES_APART` of the taller box's height apart."""
    height = max(a.box[3] - a.box[1], b.box[3] - b.box[1], 1.0)
    return face_distance(a.keypoints, b.keypoints) > FACES_APART * height


def overlapping(persons: list[Person2D], config: TrackConfig) -> set[int]:
    """Indices of detections (at least ``min_score``) whose box overlaps another's by ``flag_overlap_iou``,
    or whose box, or the other's, lies within the other by :data:`OVERLAP_MIN_COVER`."""
    return set(overlap_partners(persons, config))


def overlap_partners(persons: list[Person2D], config: TrackConfig) -> dict[int, set[int]]:
    """Each overlapping detection's index (as :func:`overlapping`) -> the indices it overlaps."""
    kept = [i for i, p in enumerate(persons) if p.score >= config.min_score]
    if len(kept) < 2:
        return {}
    boxes = np.array([persons[i].box for i in kept], dtype=np.float64)
    crowded = _overlaps(boxes, config)
    return {kept[i]: {kept[j] for j in np.nonzero(crowded[i])[0]} for i in np.nonzero(crowded.any(1))[0]}


def _overlaps(boxes: np.ndarray, config: TrackConfig) -> np.ndarray:
    """(N, N) whether each pair of (N, 4) boxes overlaps (never a box with itself)."""
    iou = box_iou(boxes, boxes)
    # IoU alone misses the overlaps that mix keypoints most: a child in front of an adult, and
    # a child half hidden behind another, whose box spans only the half that shows. Both boxes
    # are then small beside the other's, and their IoU low, however much of them it covers.
    cover = box_cover(boxes, boxes)
    crowded = (iou >= config.flag_overlap_iou) | (np.maximum(cover, cover.T) >= OVERLAP_MIN_COVER)
    np.fill_diagonal(crowded, False)
    return crowded


class OnlineTracker:
    """Frame-by-frame association; feed frames in order with :meth:`update`, then :meth:`finish`."""

    def __init__(self, config: TrackConfig, first_id: int = 0):
        from supervision.tracker.byte_tracker.kalman_filter import KalmanFilter

        self.config = config
        self._kalman = KalmanFilter()
        self._tracks: list[_Track] = []
        self._ended: list[_Track] = []
        self._next_id = first_id
        self._crowded: set[int] = set()  # detections of this frame overlapping another
        self._crowded_tracks: dict[int, tuple[int, ...]] = {}  # track -> the tracks its predicted box overlaps

    def update(self, frame: FrameDetections, skip: "set[int] | frozenset[int]" = frozenset()) -> list[int | None]:
        """Associate one frame's detections; return the raw track id of each (None: ignored).

        Args:
            skip: indices of detections to treat as absent (taken by an earlier search).
        """
        config = self.config
        persons = frame.persons
        active = [i for i in range(len(persons)) if i not in skip]
        for track in self._tracks:
            if track.state == TrackState.LOST:
                track.mean[7] = 0.0
            track.mean, track.covariance = self._kalman.predict(track.mean, track.covariance)
        scores = np.array([p.score for p in persons])
        self._crowded = {active[i] for i in overlapping([persons[i] for i in active], config)}
        # Where the tracks say people are counts too: the detector boxes only what shows of a
        # half-hidden child. Lost tracks do not count: a hidden child's prediction drifts, and
        # would hold whoever it drifts over to a stale template.
        live = [t for t in self._tracks if t.state == TrackState.CONFIRMED]
        self._crowded_tracks = {}
        if len(live) >= 2:
            near = _overlaps(np.stack([t.predicted_box() for t in live]), config)
            self._crowded_tracks = {t.track_id: tuple(live[j].track_id for j in np.nonzero(row)[0]) for t, row in zip(live, near) if row.any()}
        high = [i for i in active if persons[i].score >= config.high_score]
        low = [i for i in active if config.min_score <= persons[i].score < config.high_score]
        assigned: dict[int, int] = {}

        def associate(tracks: list[_Track], detections: list[int], max_cost: float, stage: MatchStage) -> tuple[list[_Track], list[int]]:
            if not tracks or not detections:
                return tracks, detections
            cost = self._cost(tracks, [persons[i] for i in detections])
            matches, unmatched_tracks, unmatched_dets = _assign(cost, max_cost)
            for t, d in matches:
                self._apply(tracks[t], frame.frame, detections[d], persons[detections[d]], stage)
                assigned[detections[d]] = tracks[t].track_id
            return [tracks[t] for t in unmatched_tracks], [detections[d] for d in unmatched_dets]

        pool = [t for t in self._tracks if t.state in (TrackState.CONFIRMED, TrackState.LOST)]
        left_tracks, left_high = associate(pool, high, config.max_cost, MatchStage.FIRST)
        still_confirmed = [t for t in left_tracks if t.state == TrackState.CONFIRMED]
        unmatched_confirmed, _ = associate(still_confirmed, low, config.low_max_cost, MatchStage.LOW)
        tentative = [t for t in self._tracks if t.state == TrackState.TENTATIVE]
        unmatched_tentative, left_high = associate(tentative, left_high, config.tentative_max_cost, MatchStage.TENTATIVE)

        for track in unmatched_confirmed:
            track.state = TrackState.LOST
        for track in unmatched_tentative:
            self._end(track)
        for index in sorted(left_high, key=lambda i: -scores[i]):
            # No track is born from a detection overlapping one already taken: in a crowd those
            # are duplicates and joined-up poses; a real newcomer is born once it stands clear.
            if scores[index] >= config.birth_score and not self._overlaps_taken(persons, index, assigned):
                assigned[index] = self._birth(frame.frame, index, persons[index])
        for track in [t for t in self._tracks if t.state == TrackState.LOST]:
            if frame.frame - track.last_frame > config.max_gap_frames:
                self._end(track)
        return [assigned.get(i) for i in range(len(persons))]

    def finish(self) -> list[_Track]:
        """End every live track; return every track ever made (with its observations)."""
        for track in list(self._tracks):
            self._end(track)
        return sorted(self._ended, key=lambda t: t.track_id)

    def _overlaps_taken(self, persons: list[Person2D], index: int, assigned: dict[int, int]) -> bool:
        """Whether detection ``index`` repeats one already taken: in much the same box, with the face
        in the same place. BlazePose finds a person by the face, so a pose with a face of its own
        is someone else, however much of the taken person's body it borrowed (an adult behind a
        child is found as the adult's head on the child's legs)."""
        if index not in self._crowded or not assigned:
            return False
        taken = [i for i in assigned if box_iou(np.array([persons[index].box]), np.array([persons[i].box]))[0, 0] >= self.config.birth_max_iou]
        return any(not _faces_apart(persons[index], persons[i]) for i in taken)

    def _cost(self, tracks: list[_Track], persons: list[Person2D]) -> np.ndarray:
        """(T, D) match cost; ``_BLOCKED`` where the shift gate forbids a pair."""
        config = self.config
        predicted = np.stack([t.predicted_box() for t in tracks])
        boxes = np.array([p.box for p in persons], dtype=np.float64)
        iou = box_iou(predicted, boxes)
        track_points = np.stack([t.predicted_keypoints() for t in tracks])
        det_points = np.array([p.keypoints for p in persons], dtype=np.float64)
        area = (predicted[:, 2] - predicted[:, 0]) * (predicted[:, 3] - predicted[:, 1])
        similarity = config.iou_weight * iou + (1 - config.iou_weight) * oks(track_points, det_points, area)
        centres_t = (predicted[:, None, :2] + predicted[:, None, 2:]) / 2
        centres_d = (boxes[None, :, :2] + boxes[None, :, 2:]) / 2
        heights = np.maximum(predicted[:, 3] - predicted[:, 1], 1.0)[:, None]
        shift = np.linalg.norm(centres_t - centres_d, axis=-1) / heights
        return np.where(shift <= config.max_shift, 1.0 - similarity, _BLOCKED)

    def _observation(
        self, frame: int, index: int, track_id: int, person: Person2D, stage: MatchStage, crowded_with: tuple[int, ...] = ()
    ) -> Observation:
        return make_observation(frame, index, track_id, person, stage, self.config, crowded_with)

    def _apply(self, track: _Track, frame: int, index: int, person: Person2D, stage: MatchStage) -> None:
        box = np.asarray(person.box, dtype=np.float64)
        mean, covariance = self._kalman.update(track.mean, track.covariance, _xyah(box))
        crowded_with = self._crowded_tracks.get(track.track_id, ())
        if crowded_with or index in self._crowded:
            # Overlapping people: BlazePose may have joined one's upper body to the other's legs.
            # Move only a little towards the box and keep the velocity and keypoint template, so
            # the track comes out of a crossing the way it went in.
            mean = track.mean + CROWDED_GAIN * (mean - track.mean)
            mean[4:] = track.mean[4:]
        else:
            track.keypoints = np.asarray(person.keypoints, dtype=np.float64)
            track.last_box = box
        track.mean, track.covariance = mean, covariance
        track.last_frame = frame
        track.hits += 1
        track.observations.append(self._observation(frame, index, track.track_id, person, stage, crowded_with))
        if track.state == TrackState.LOST:
            track.state = TrackState.CONFIRMED
        elif track.state == TrackState.TENTATIVE and track.hits >= self.config.birth_frames:
            track.state = TrackState.CONFIRMED

    def _birth(self, frame: int, index: int, person: Person2D) -> int:
        box = np.asarray(person.box, dtype=np.float64)
        mean, covariance = self._kalman.initiate(_xyah(box))
        state = TrackState.CONFIRMED if self.config.birth_frames <= 1 else TrackState.TENTATIVE
        track = _Track(self._next_id, mean, covariance, np.asarray(person.keypoints, dtype=np.float64), box, frame, state)
        track.observations.append(self._observation(frame, index, track.track_id, person, MatchStage.BIRTH))
        self._next_id += 1
        self._tracks.append(track)
        return track.track_id

    def _end(self, track: _Track) -> None:
        track.state = TrackState.ENDED
        self._tracks.remove(track)
        self._ended.append(track)


def make_observation(
    frame: int, index: int, track_id: int, person: Person2D, stage: MatchStage, config: TrackConfig, crowded_with: tuple[int, ...] = ()
) -> Observation:
    """The :class:`Observation` of one detection assigned to a track, its keypoints counted with
    ``config.flag_keypoint_confidence``."""
    points = np.asarray(person.keypoints, dtype=np.float64)
    confident = int((points[:, 2] >= config.flag_keypoint_confidence).sum())
    cues = body_cues(points, person.box, config.flag_keypoint_confidence)
    return Observation(
        frame, index, track_id, tuple(person.box), float(person.score), confident, stage, bool(crowded_with), crowded_with,
        cues.supported, cues.face, cues.body, cues.orientation,
    )


def _assign(cost: np.ndarray, max_cost: float) -> tuple[list[tuple[int, int]], list[int], list[int]]:
    """Hungarian matching refusing pairs costlier than ``max_cost`` (supervision's assignment)."""
    from supervision.tracker.byte_tracker.matching import linear_assignment

    matches, unmatched_a, unmatched_b = linear_assignment(cost.astype(np.float64), thresh=max_cost)
    return [(int(a), int(b)) for a, b in matches], sorted(int(a) for a in unmatched_a), sorted(int(b) for b in unmatched_b)
