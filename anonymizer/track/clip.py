"""Tracking one clip: association, fragment merging, final ids and low-confidence flags.

:func:`track_clip` makes one pass over a clip's detections and keeps only a few numbers per
detection, so memory stays small for long clips; :func:`tracked_frames` makes a second pass that
writes the :class:`~anonymizer.core.records.TrackedFrame` records.

Final track ids are 0, 1, ... in order of first appearance; a rerun with a confirmed child's
lower thresholds keeps the ids of the plain run the steward named tracks from
(:func:`keep_reference_ids`). An observation is flagged when its
detection scored below ``high_score`` (``low_score``), had fewer than ``flag_min_keypoints``
keypoints of at least ``flag_keypoint_confidence`` (``few_keypoints``), or overlapped another
person's box by ``flag_overlap_iou`` or more, or its track's predicted box overlapped another
track's (``overlap``: during a crossing the keypoints of two people mix; see
:func:`~anonymizer.track.bytetrack.overlapping`), or is upside down in a track that is not
(``upside_down``, see :mod:`anonymizer.track.support`). Overlaps count only with someone
else: a rejected track's detections and an absorbed duplicate's do not flag the person under
them. Flagged observations are kept out of ``tracks.jsonl``, so the fit interpolates over
them instead of fitting them as if they were good, and are listed per track in the summary.

After merging, duplicate tracks of one person are absorbed into one and tracks that are not
people (no body over enough frames, a small box on someone's head) are marked ``rejected``
(:mod:`anonymizer.track.support`): they keep an id in the summary, for the steward to see, but
none of their observations reach ``tracks.jsonl``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import Enum
from typing import Callable, Iterable, Iterator

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from anonymizer.core.records import FrameDetections, TrackedFrame, TrackedPerson
from anonymizer.track.bytetrack import OnlineTracker, overlap_partners
from anonymizer.track.config import TrackConfig
from anonymizer.track.fragments import merge_fragments
from anonymizer.track.observation import MatchStage, Observation
from anonymizer.track.support import Judgement, RejectReason, judge_tracks, supported_count


class TrackFlag(str, Enum):
    LOW_SCORE = "low_score"
    FEW_KEYPOINTS = "few_keypoints"
    OVERLAP = "overlap"
    UPSIDE_DOWN = "upside_down"  # inverted in a track that is not (the detector's flip)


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
    rejected: RejectReason | None = Field(None, description="not a person (see anonymizer.track.support): reported, never written to tracks.jsonl")
    supported_frames: int = Field(0, ge=0, description="observations showing a torso and a limb")
    mean_score: float = Field(ge=0, le=1)
    median_height_px: float = Field(ge=0, description="median box height")


class TrackingSummary(_Frozen):
    """What tracking made of one clip (``track_summary.json``)."""

    frames: int = Field(ge=0)
    tracks: list[TrackSummary]
    ignored_detections: int = Field(ge=0, description="below min_score")
    untracked_detections: int = Field(ge=0, description="at least min_score but joined to no track and not starting one, or a duplicate of a track's own")
    untracked_frames: list[int] = Field(description="frames holding an untracked detection (first 100)")


@dataclass
class TrackingResult:
    summary: TrackingSummary
    # (frame, detection index) -> (final track id, flags)
    assignments: dict[tuple[int, int], tuple[int, frozenset[TrackFlag]]] = field(default_factory=dict)

    def good(self, frame: int, index: int) -> bool:
        assignment = self.assignments.get((frame, index))
        return assignment is not None and not assignment[1] and assignment[0] not in self.rejected

    @property
    def rejected(self) -> set[int]:
        """Final ids of the tracks that are not people."""
        return {t.track_id for t in self.summary.tracks if t.rejected is not None}


def _flags(observation: Observation, overlap: bool, config: TrackConfig, flipped: bool = False) -> frozenset[TrackFlag]:
    flags = set()
    if flipped:
        flags.add(TrackFlag.UPSIDE_DOWN)
    if observation.score < config.high_score or observation.stage == MatchStage.LOW:
        flags.add(TrackFlag.LOW_SCORE)
    if observation.confident_keypoints < config.flag_min_keypoints:
        flags.add(TrackFlag.FEW_KEYPOINTS)
    if overlap:
        flags.add(TrackFlag.OVERLAP)
    return frozenset(flags)


def _overlap_test(overlaps: dict[tuple[int, int], set[int]], root: dict[int, int], judgement: Judgement) -> Callable[[int, Observation], bool]:
    """Whether an observation of a track overlaps someone else: a detection or a track that is
    not a rejected track's nor an absorbed duplicate's. A copy that is no person (an upside-down
    pose over a child, a pose on a mother's head) mixes nobody's keypoints, and must not keep the
    person under it from the fit."""
    excluded = set(judgement.dropped)
    excluded.update(key for chain in judgement.rejected for key in judgement.tracks[chain])

    def final(raw_id: int) -> int:
        chain = root[raw_id]
        while chain in judgement.absorbed:
            chain = judgement.absorbed[chain]
        return chain

    def test(chain: int, observation: Observation) -> bool:
        partners = overlaps.get((observation.frame, observation.index), ())
        if any((observation.frame, j) not in excluded for j in partners):
            return True
        return any(final(r) != chain and final(r) not in judgement.rejected for r in observation.crowded_with)

    return test


def track_clip(frames: Iterable[FrameDetections], config: TrackConfig) -> TrackingResult:
    """Track a clip's detections (one pass); see the module docstring."""
    tracker = OnlineTracker(config)
    overlaps: dict[tuple[int, int], set[int]] = {}  # (frame, index) -> the detections it overlaps
    ignored = 0
    untracked: list[tuple[int, int]] = []
    n_frames = 0
    for frame in frames:
        n_frames += 1
        overlaps.update(((frame.frame, i), partners) for i, partners in overlap_partners(frame.persons, config).items())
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
    for observations in chains.values():
        observations.sort(key=lambda o: o.frame)
    # A still image, or a clip shorter than a track's minimum, is fitted frame by frame.
    judgement = judge_tracks(chains, min(config.min_track_frames, max(n_frames, 1)))
    by_key = {(o.frame, o.index): o for observations in chains.values() for o in observations}
    fragments_in = {chain: sum(1 for r in raw if root[r] == chain) for chain in chains}
    for weak, strong in judgement.absorbed.items():
        while strong in judgement.absorbed:
            strong = judgement.absorbed[strong]
        fragments_in[strong] += fragments_in[weak]
    kept = judgement.tracks
    overlapping_someone = _overlap_test(overlaps, root, judgement)
    order = sorted(kept, key=lambda r: (min(k[0] for k in kept[r]), r))
    assignments: dict[tuple[int, int], tuple[int, frozenset[TrackFlag]]] = {}
    summaries = []
    for final_id, root_id in enumerate(order):
        observations = sorted((by_key[k] for k in kept[root_id]), key=lambda o: o.frame)
        flagged = []
        for observation in observations:
            overlap = overlapping_someone(root_id, observation)
            flags = _flags(observation, overlap, config, judgement.against_orientation(root_id, observation))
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
                merged_fragments=fragments_in[root_id],
                is_fragment=good < config.min_track_frames,
                rejected=judgement.rejected.get(root_id),
                supported_frames=supported_count(observations, root_id in judgement.inverted),
                mean_score=float(np.mean([o.score for o in observations])),
                median_height_px=float(np.median([o.box[3] - o.box[1] for o in observations])),
            )
        )
    untracked.extend(sorted(judgement.dropped))
    summary = TrackingSummary(
        frames=n_frames,
        tracks=summaries,
        ignored_detections=ignored,
        untracked_detections=len(untracked),
        untracked_frames=sorted({f for f, _ in untracked})[:100],
    )
    return TrackingResult(summary=summary, assignments=assignments)


def tracked_frames(
    frames: Iterable[FrameDetections], result: TrackingResult, include_flagged: bool = False, include_rejected: bool = False
) -> Iterator[TrackedFrame]:
    """One :class:`TrackedFrame` per input frame, with each tracked detection under its final id.

    Args:
        frames: the same detections :func:`track_clip` saw, in the same order.
        include_flagged: also give flagged observations (for evaluation; the stage leaves them out).
        include_rejected: also give the tracks that are not people (for evaluation).
    """
    rejected = set() if include_rejected else result.rejected
    for frame in frames:
        persons = []
        for index, person in enumerate(frame.persons):
            assignment = result.assignments.get((frame.frame, index))
            if assignment is None or (assignment[1] and not include_flagged) or assignment[0] in rejected:
                continue
            persons.append(TrackedPerson(track_id=assignment[0], person=person))
        persons.sort(key=lambda p: p.track_id)
        yield TrackedFrame(frame=frame.frame, persons=persons)


# A track follows a reference track in a frame where their boxes overlap this much (IoU) ...
ANCHOR_MIN_IOU = 0.5
# ... and takes its id when it does so in this share of the reference track's frames.
ANCHOR_MIN_SHARE = 0.5


def keep_reference_ids(
    result: TrackingResult, frames: Iterable[FrameDetections], reference: Iterable[TrackedFrame], reference_ids: Iterable[int]
) -> TrackingResult:
    """``result`` renumbered so that each track following a track of an earlier run of the clip
    (``reference``: its ``tracks.jsonl`` frames) keeps that track's id; the others get ids above
    every id of ``reference_ids`` (the earlier run's whole summary), in order of first appearance.

    A steward's override names tracks by id. Where a rerun tracks the clip differently (lower
    thresholds for a child the override confirms find the child earlier, and ids follow first
    appearance), the override must still name the person the steward saw under that id.

    Args:
        frames: the detections ``result`` was tracked from, in order.
    """
    boxes: dict[int, dict[int, tuple]] = {}  # track -> frame -> box
    for frame in frames:
        for index, person in enumerate(frame.persons):
            assignment = result.assignments.get((frame.frame, index))
            if assignment is not None:
                boxes.setdefault(assignment[0], {})[frame.frame] = person.box
    earlier: dict[int, dict[int, tuple]] = {}
    for tracked in reference:
        for person in tracked.persons:
            earlier.setdefault(person.track_id, {})[tracked.frame] = person.person.box
    pairs = []
    for track, seen in boxes.items():
        for old, old_seen in earlier.items():
            shared = sorted(seen.keys() & old_seen.keys())
            if not shared:
                continue
            iou = _paired_iou(np.array([seen[f] for f in shared]), np.array([old_seen[f] for f in shared]))
            following = int((iou >= ANCHOR_MIN_IOU).sum())
            if following >= max(1.0, ANCHOR_MIN_SHARE * len(old_seen)):
                pairs.append((following, track, old))
    mapping: dict[int, int] = {}
    for _, track, old in sorted(pairs, key=lambda p: (-p[0], p[1], p[2])):
        if track not in mapping and old not in mapping.values():
            mapping[track] = old
    next_id = max([*reference_ids, *mapping.values(), -1]) + 1
    for summary in sorted(result.summary.tracks, key=lambda t: (t.first_frame, t.track_id)):
        if summary.track_id not in mapping:
            mapping[summary.track_id] = next_id
            next_id += 1
    tracks = sorted((t.model_copy(update={"track_id": mapping[t.track_id]}) for t in result.summary.tracks), key=lambda t: t.track_id)
    assignments = {key: (mapping[track], flags) for key, (track, flags) in result.assignments.items()}
    return TrackingResult(summary=result.summary.model_copy(update={"tracks": tracks}), assignments=assignments)


def _paired_iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(N,) IoU of each box of (N, 4) ``a`` with the box of ``b`` in the same row."""
    width = np.clip(np.minimum(a[:, 2], b[:, 2]) - np.maximum(a[:, 0], b[:, 0]), 0, None)
    height = np.clip(np.minimum(a[:, 3], b[:, 3]) - np.maximum(a[:, 1], b[:, 1]), 0, None)
    inter = width * height
    union = (a[:, 2] - a[:, 0]) * (a[:, 3] - a[:, 1]) + (b[:, 2] - b[:, 0]) * (b[:, 3] - b[:, 1]) - inter
    return inter / np.maximum(union, 1e-9)
