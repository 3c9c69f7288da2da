"""Tracking one clip: association, fragment merging, final ids and low-confidence flags.

:func:`track_clip` makes one pass over a clip's detections and keeps only a few numbers per
detection, so memory stays small for long clips; :func:`tracked_frames` makes a second pass that
writes the :class:`~anonymizer.core.records.TrackedFrame` records.

Final track ids are 0, 1, ... in order of first appearance. An observation is flagged when its
detection scored below ``high_score`` (``low_score``), had fewer than ``flag_min_keypoints``
keypoints of at least ``flag_keypoint_confidence`` (``few_keypoints``), or overlapped another
person's box by ``flag_overlap_iou`` or more, or its track's predicted box overlapped another
track's (``overlap``: during a crossing the keypoints of two people mix; see
:func:`~anonymizer.track.bytetrack.overlapping`). Flagged observations are kept out of ``tracks.jsonl``, so the fit interpolates over
them instead of fitting them as if they were good, and are listed per track in the summary.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import Enum
from typing import Iterable, Iterator

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from anonymizer.core.records import FrameDetections, TrackedFrame, TrackedPerson
from anonymizer.track.bytetrack import MatchStage, Observation, OnlineTracker, overlapping
from anonymizer.track.config import TrackConfig
from anonymizer.track.fragments import merge_fragments


class TrackFlag(str, Enum):
    LOW_SCORE = "low_score"
    FEW_KEYPOINTS = "few_keypoints"
    OVERLAP = "overlap"


class _Frozen(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")


class FlaggedFrame(_Frozen):
    frame: int = Field(ge=0)
    reasons: list[TrackFlag]


class TrackSummary(_Frozen):
    """One final track of a clip."""

    track_id: int = Field(ge=0)
    first_frame: int = Field(ge=0)
    last_frame: int = Field(ge=0)
    observed_frames: int = Field(ge=1, description="frames with a detection of this track, flagged ones included")
    good_frames: int = Field(ge=0, description="observed frames not flagged: those written to tracks.jsonl")
    missing_frames: int = Field(ge=0, description="frames between first and last without a detection")
    flagged: list[FlaggedFrame] = Field(description="observations kept out of tracks.jsonl, and why")
    merged_fragments: int = Field(ge=1, description="raw tracklets joined into this track")
    is_fragment: bool = Field(description="fewer good frames than min_track_frames: reported, not fitted")
    mean_score: float = Field(ge=0, le=1)
    median_height_px: float = Field(ge=0, description="median box height")


class TrackingSummary(_Frozen):
    """What tracking made of one clip (``track_summary.json``)."""

    frames: int = Field(ge=0)
    tracks: list[TrackSummary]
    ignored_detections: int = Field(ge=0, description="below min_score")
    untracked_detections: int = Field(ge=0, description="at least min_score but joined to no track and not starting one")
    untracked_frames: list[int] = Field(description="frames holding an untracked detection (first 100)")


@dataclass
class TrackingResult:
    summary: TrackingSummary
    # (frame, detection index) -> (final track id, flags)
    assignments: dict[tuple[int, int], tuple[int, frozenset[TrackFlag]]] = field(default_factory=dict)

    def good(self, frame: int, index: int) -> bool:
        assignment = self.assignments.get((frame, index))
        return assignment is not None and not assignment[1]


def _flags(observation: Observation, overlap: bool, config: TrackConfig) -> frozenset[TrackFlag]:
    flags = set()
    if observation.score < config.high_score or observation.stage == MatchStage.LOW:
        flags.add(TrackFlag.LOW_SCORE)
    if observation.confident_keypoints < config.flag_min_keypoints:
        flags.add(TrackFlag.FEW_KEYPOINTS)
    if overlap:
        flags.add(TrackFlag.OVERLAP)
    return frozenset(flags)


def track_clip(frames: Iterable[FrameDetections], config: TrackConfig) -> TrackingResult:
    """Track a clip's detections (one pass); see the module docstring."""
    tracker = OnlineTracker(config)
    overlaps: set[tuple[int, int]] = set()
    ignored = 0
    untracked: list[tuple[int, int]] = []
    n_frames = 0
    for frame in frames:
        n_frames += 1
        overlaps.update((frame.frame, i) for i in overlapping(frame.persons, config))
        ids = tracker.update(frame)
        for index, (person, track_id) in enumerate(zip(frame.persons, ids)):
            if person.score < config.min_score:
                ignored += 1
            elif track_id is None:
                untracked.append((frame.frame, index))
    raw = {t.track_id: t.observations for t in tracker.finish() if t.observations}
    root = merge_fragments(raw, config)
    chains: dict[int, list[Observation]] = {}
    for raw_id, observations in raw.items():
        chains.setdefault(root[raw_id], []).extend(observations)
    order = sorted(chains, key=lambda r: (min(o.frame for o in chains[r]), r))
    assignments: dict[tuple[int, int], tuple[int, frozenset[TrackFlag]]] = {}
    summaries = []
    for final_id, root_id in enumerate(order):
        observations = sorted(chains[root_id], key=lambda o: o.frame)
        flagged = []
        for observation in observations:
            overlap = observation.crowded or (observation.frame, observation.index) in overlaps
            flags = _flags(observation, overlap, config)
            assignments[(observation.frame, observation.index)] = (final_id, flags)
            if flags:
                flagged.append(FlaggedFrame(frame=observation.frame, reasons=sorted(flags, key=lambda f: f.value)))
        frames_seen = sorted({o.frame for o in observations})
        good = len(observations) - len(flagged)
        summaries.append(
            TrackSummary(
                track_id=final_id,
                first_frame=frames_seen[0],
                last_frame=frames_seen[-1],
                observed_frames=len(frames_seen),
                good_frames=good,
                missing_frames=frames_seen[-1] - frames_seen[0] + 1 - len(frames_seen),
                flagged=flagged,
                merged_fragments=sum(1 for r in raw if root[r] == root_id),
                is_fragment=good < config.min_track_frames,
                mean_score=float(np.mean([o.score for o in observations])),
                median_height_px=float(np.median([o.box[3] - o.box[1] for o in observations])),
            )
        )
    summary = TrackingSummary(
        frames=n_frames,
        tracks=summaries,
        ignored_detections=ignored,
        untracked_detections=len(untracked),
        untracked_frames=sorted({f for f, _ in untracked})[:100],
    )
    return TrackingResult(summary=summary, assignments=assignments)


def tracked_frames(frames: Iterable[FrameDetections], result: TrackingResult, include_flagged: bool = False) -> Iterator[TrackedFrame]:
    """One :class:`TrackedFrame` per input frame, with each tracked detection under its final id.

    Args:
        frames: the same detections :func:`track_clip` saw, in the same order.
        include_flagged: also give flagged observations (for evaluation; the stage leaves them out).
    """
    for frame in frames:
        persons = []
        for index, person in enumerate(frame.persons):
            assignment = result.assignments.get((frame.frame, index))
            if assignment is None or (assignment[1] and not include_flagged):
                continue
            persons.append(TrackedPerson(track_id=assignment[0], person=person))
        persons.sort(key=lambda p: p.track_id)
        yield TrackedFrame(frame=frame.frame, persons=persons)
