"""A simple online tracker: Hungarian matching on box IoU and keypoint similarity.

Cost of pairing a live track with a detection is ``1 - (w * IoU + (1 - w) * OKS-like
similarity)`` between the track's last box/keypoints and the detection. A later issue replaces
this with ByteTrack-style association and fragment merging.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Iterable, Iterator

import numpy as np
from scipy.optimize import linear_sum_assignment

from anonymizer.core.records import FrameDetections, Person2D, TrackedFrame, TrackedPerson
from anonymizer.track.config import TrackConfig

logger = logging.getLogger(__name__)


def box_iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """IoU between (N, 4) and (M, 4) boxes (x0, y0, x1, y1) -> (N, M)."""
    x0 = np.maximum(a[:, None, 0], b[None, :, 0])
    y0 = np.maximum(a[:, None, 1], b[None, :, 1])
    x1 = np.minimum(a[:, None, 2], b[None, :, 2])
    y1 = np.minimum(a[:, None, 3], b[None, :, 3])
    inter = np.clip(x1 - x0, 0, None) * np.clip(y1 - y0, 0, None)
    area_a = (a[:, 2] - a[:, 0]) * (a[:, 3] - a[:, 1])
    area_b = (b[:, 2] - b[:, 0]) * (b[:, 3] - b[:, 1])
    union = area_a[:, None] + area_b[None, :] - inter
    return np.where(union > 0, inter / np.maximum(union, 1e-9), 0.0)


def keypoint_similarity(a: np.ndarray, b: np.ndarray, box_scale: np.ndarray) -> np.ndarray:
    """OKS-like similarity of (N, K, 3) and (M, K, 3) keypoints with (N,) box scales -> (N, M).

    Each shared confident keypoint contributes exp(-d^2 / (2 (0.1 s)^2)), s the track's box size.
    """
    va = a[:, None, :, 2] > 0.3
    vb = b[None, :, :, 2] > 0.3
    both = va & vb
    d2 = ((a[:, None, :, :2] - b[None, :, :, :2]) ** 2).sum(-1)
    scale2 = (0.1 * box_scale[:, None, None]) ** 2 * 2
    sim = np.exp(-d2 / np.maximum(scale2, 1e-9))
    count = both.sum(-1)
    return np.where(count > 0, (sim * both).sum(-1) / np.maximum(count, 1), 0.0)


@dataclass
class _Live:
    track_id: int
    last_frame: int
    box: np.ndarray
    keypoints: np.ndarray
    frames: list[int] = field(default_factory=list)


def track_detections(frames: Iterable[FrameDetections], config: TrackConfig) -> Iterator[TrackedFrame]:
    """Assign a track id to every kept detection, frame by frame (streaming)."""
    live: list[_Live] = []
    next_id = 0
    for frame in frames:
        persons = [p for p in frame.persons if p.score >= config.min_score]
        live = [t for t in live if frame.frame - t.last_frame <= config.max_gap_frames + 1]
        assigned: dict[int, int] = {}
        if persons and live:
            det_boxes = np.array([p.box for p in persons], dtype=np.float64)
            det_kp = np.array([p.keypoints for p in persons], dtype=np.float64)
            trk_boxes = np.stack([t.box for t in live])
            trk_kp = np.stack([t.keypoints for t in live])
            scale = np.maximum(trk_boxes[:, 2] - trk_boxes[:, 0], trk_boxes[:, 3] - trk_boxes[:, 1])
            similarity = config.iou_weight * box_iou(trk_boxes, det_boxes) + (1 - config.iou_weight) * keypoint_similarity(trk_kp, det_kp, scale)
            cost = 1.0 - similarity
            rows, cols = linear_sum_assignment(cost)
            for r, c in zip(rows, cols):
                if cost[r, c] <= config.max_cost:
                    assigned[c] = r
        out = []
        for index, person in enumerate(persons):
            if index in assigned:
                track = live[assigned[index]]
            else:
                track = _Live(track_id=next_id, last_frame=frame.frame, box=np.zeros(4), keypoints=np.zeros((1, 3)))
                next_id += 1
                live.append(track)
            track.last_frame = frame.frame
            track.box = np.array(person.box, dtype=np.float64)
            track.keypoints = np.array(person.keypoints, dtype=np.float64)
            out.append(TrackedPerson(track_id=track.track_id, person=person))
        yield TrackedFrame(frame=frame.frame, persons=out)


def track_lengths(frames: Iterable[TrackedFrame]) -> dict[int, int]:
    counts: dict[int, int] = {}
    for frame in frames:
        for tracked in frame.persons:
            counts[tracked.track_id] = counts.get(tracked.track_id, 0) + 1
    return counts


def person_array(person: Person2D) -> np.ndarray:
    """(23, 3) keypoints of a detection."""
    return np.asarray(person.keypoints, dtype=np.float64)
