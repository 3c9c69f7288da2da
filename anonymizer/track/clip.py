"""Tracking one clip: association, fragment merging, final ids and low-confidence flags.

:func:`track_clip` makes one pass over a clip's detections and keeps only a few numbers per
detection, so memory stays small for long clips; :func:`tracked_frames` makes a second pass that
writes the :class:`~anonymizer.core.records.TrackedFrame` records. A confirmed child's search
(:meth:`~anonymizer.track.config.TrackConfig.for_confirmed_child`) holds the clip's detections
and tracks them twice, the lower thresholds only adding to the plain ones' tracks (see
:func:`_search_adding`).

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
them, nor does a detection no track took that is sure of its keypoints and shows no body the
right way up (a pose of the person's own feet). Flagged observations are kept out of
``tracks.jsonl``, so the fit interpolates over them instead of fitting them as if they were
good, and are listed per track in the summary.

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
from anonymizer.detect.similarity import box_cover, box_iou
from anonymizer.track.bytetrack import OnlineTracker, make_observation, overlap_partners
from anonymizer.track.config import TrackConfig
from anonymizer.track.fragments import merge_fragments
from anonymizer.track.observation import MatchStage, Observation
from anonymizer.track.support import Judgement, RejectReason, body_cues, judge_tracks, supported_count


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


def _overlap_test(
    overlaps: dict[tuple[int, int], set[int]], root: dict[int, int], judgement: Judgement, not_people: "set[int] | frozenset[int]" = frozenset()
) -> Callable[[int, Observation], bool]:
    """Whether an observation of a track overlaps someone else: a detection or a track that is
    not a rejected track's nor an absorbed duplicate's. A copy that is no person (an upside-down
    pose over a child, a pose on a mother's head) mixes nobody's keypoints, and must not keep the
    person under it from the fit. ``not_people``: further tracks that count as no one (in a
    confirmed child's search, the fragments: see :func:`_result`)."""
    nobody = set(judgement.rejected) | set(not_people)
    excluded = set(judgement.dropped)
    excluded.update(key for chain in nobody for key in judgement.tracks[chain])

    def final(raw_id: int) -> int:
        chain = root[raw_id]
        while chain in judgement.absorbed:
            chain = judgement.absorbed[chain]
        return chain

    def test(chain: int, observation: Observation) -> bool:
        partners = overlaps.get((observation.frame, observation.index), ())
        if any((observation.frame, j) not in excluded for j in partners):
            return True
        return any(final(r) != chain and final(r) not in nobody for r in observation.crowded_with)

    return test


@dataclass
class _Online:
    """What one online pass over a clip made: raw tracks and the detections no track took."""

    raw: dict[int, list[Observation]]  # raw track id -> its observations, frame order
    overlaps: dict[tuple[int, int], set[int]]  # (frame, index) -> the detections it overlaps
    ignored: int  # below min_score
    untracked: list[tuple[int, int]]
    n_frames: int


def _online(frames: Iterable[FrameDetections], config: TrackConfig, skip: dict[int, set[int]] | None = None, first_id: int = 0) -> _Online:
    """One pass of the online tracker; ``skip``: frame -> detections it treats as absent."""
    tracker = OnlineTracker(config, first_id)
    overlaps: dict[tuple[int, int], set[int]] = {}
    ignored = 0
    untracked: list[tuple[int, int]] = []
    n_frames = 0
    for frame in frames:
        n_frames += 1
        absent = skip.get(frame.frame, set()) if skip is not None else set()
        partners_of = overlap_partners(frame.persons, config)
        ids = tracker.update(frame, absent)
        # A detection no track took, sure of its keypoints yet showing no body the right way up,
        # overlaps nobody: BlazePose makes such poses of a person's own feet or face once the
        # person is painted out (a real infant's feet, upside down; a real baby's face, 20 px
        # wide), and they mix no one's keypoints with the person's. A weak pose still counts:
        # too little of it is seen to say it is no one.
        near = set().union(*partners_of.values()) if partners_of else set()
        nobody = {j for j in near if ids[j] is None and _sure_of_no_body(frame.persons[j], config)}
        for i, partners in partners_of.items():
            if someone := partners - nobody:
                overlaps[(frame.frame, i)] = someone
        for index, (person, track_id) in enumerate(zip(frame.persons, ids)):
            if index in absent:
                continue
            if person.score < config.min_score:
                ignored += 1
            elif track_id is None:
                untracked.append((frame.frame, index))
    raw = {t.track_id: t.observations for t in tracker.finish() if t.observations}
    return _Online(raw, overlaps, ignored, untracked, n_frames)


def _sure_of_no_body(person, config: TrackConfig) -> bool:
    """Whether one detection has ``flag_min_keypoints`` confident keypoints and still shows no
    body the right way up (:func:`~anonymizer.track.support.body_cues`)."""
    points = np.asarray(person.keypoints, dtype=np.float64)
    if int((points[:, 2] >= config.flag_keypoint_confidence).sum()) < config.flag_min_keypoints:
        return False
    return not body_cues(points, person.box, config.flag_keypoint_confidence).supported


def _chains(raw: dict[int, list[Observation]], root: dict[int, int]) -> dict[int, list[Observation]]:
    chains: dict[int, list[Observation]] = {}
    for raw_id, observations in raw.items():
        chains.setdefault(root[raw_id], []).extend(observations)
    for observations in chains.values():
        observations.sort(key=lambda o: o.frame)
    return chains


def track_clip(frames: Iterable[FrameDetections], config: TrackConfig) -> TrackingResult:
    """Track a clip's detections (one pass; two where ``config`` is a confirmed child's search,
    see :func:`_search_adding`); see the module docstring."""
    if config.plain_thresholds is not None:
        return _search_adding(list(frames), config)
    online = _online(frames, config)
    root = merge_fragments(online.raw, config)
    return _result(online.raw, root, online.overlaps, online.ignored, online.untracked, online.n_frames, config)


# A confirmed child's search: a detection the plain search left lying this much inside (or
# around) a person it tracks, seen or between two sightings, is part of them, not someone new ...
SEARCH_INSIDE_COVER = 0.5
# ... and fills a frame that person was missed in where its box overlaps where they were this much.
GAP_MIN_IOU = 0.5
# A track resting on what only the lower thresholds found (no person of the plain search in it)
# needs a body in this share of its frames, not the plain MIN_SUPPORTED_SHARE: a lowered
# detector threshold brings poses of wall patterns and bits of people that show a body now and
# then (a real clip's junk tracks: 3 of 11 and 3 of 8 frames; a dim infant: every frame) ...
SEARCH_MIN_SUPPORTED_SHARE = 0.5
# ... and any track of the search, where the plain search tracks people in its frames, needs a
# box whose longer side is at least this share of the tallest one's height (a real clip's junk
# tracks: 0.03-0.09 of the runner; a 3-year-old at 8 m beside an adult at 3 m: about 0.2; a
# lying infant beside its mother: over 0.3).
SEARCH_MIN_SIZE_RATIO = 0.125


def _presence(chains: dict[int, list[Observation]]) -> dict[int, dict[int, np.ndarray]]:
    """Frame -> chain -> its box there: observed, or interpolated between two observations."""
    boxes: dict[int, dict[int, np.ndarray]] = {}
    for chain, observations in chains.items():
        frames = np.array([o.frame for o in observations])
        seen = np.array([o.box for o in observations], dtype=np.float64)
        for frame in range(int(frames[0]), int(frames[-1]) + 1):
            box = np.array([np.interp(frame, frames, seen[:, k]) for k in range(4)])
            boxes.setdefault(frame, {})[chain] = box
    return boxes


def _search_adding(frames: list[FrameDetections], config: TrackConfig) -> TrackingResult:
    """A confirmed child's search: lower thresholds that only add to what the plain ones find.

    A session with a confirmed child is detected with a lower detector threshold too, and the
    poses it adds (a hand, a crumpled paper, a person's own outline, a wall pattern) are many
    and often score as well as people. Tracked together with the people at low thresholds, they
    pulled a person's track off them, took the person's later detections into tracks of their
    own, flagged the person as overlapped, and became tracks of their own, so that the real
    clips lost more than half of their usable frames and gained false tracks. So:

    1. The clip is tracked with the plain thresholds first (``config.plain()``); those tracks
       stay as they are.
    2. Each frame a plain person (a judged track of ``min_track_frames`` observations) was missed
       in, between two sightings, takes the leftover detection much where they were
       (:data:`GAP_MIN_IOU`, box heights within ``merge_max_size_ratio``).
    3. The leftovers not lying in or around a plain track (:data:`SEARCH_INSIDE_COVER`) are
       tracked with the lower thresholds: the people the plain search missed altogether, such
       as a small, lying or dimly lit child; those tracks may join a plain one (a child seen
       weakly before the plain search found them) or each other.
    4. A track holding no plain person needs a body in :data:`SEARCH_MIN_SUPPORTED_SHARE` of
       its frames, and any track a box of :data:`SEARCH_MIN_SIZE_RATIO` of the tallest plain
       person beside it; the others are rejected.
    5. A detection flags whoever it overlaps only where it is tracked, and not in a fragment
       (see :func:`_result`).
    """
    plain_config = config.plain()
    first = _online(frames, plain_config)
    plain_root = merge_fragments(first.raw, plain_config)
    plain_chains = _chains(first.raw, plain_root)
    plain_judgement = judge_tracks(plain_chains, min(plain_config.min_track_frames, max(len(frames), 1)))
    # Only people fill their gaps: a junk track of the plain search must not grow on weak detections.
    plain_people = {
        c for c, keys in plain_judgement.tracks.items() if c not in plain_judgement.rejected and len(keys) >= plain_config.min_track_frames
    }
    taken = {(o.frame, o.index) for observations in first.raw.values() for o in observations}
    presence = _presence(plain_chains)
    skip: dict[int, set[int]] = {}
    for frame in frames:
        here = presence.get(frame.frame, {})
        left = [i for i in range(len(frame.persons)) if (frame.frame, i) not in taken]
        skip[frame.frame] = set(range(len(frame.persons))) - set(left)
        if not here or not left:
            continue
        chains = list(here)
        people = np.stack([here[c] for c in chains])
        boxes = np.array([frame.persons[i].box for i in left], dtype=np.float64)
        iou = box_iou(boxes, people)  # (L, C)
        inside = np.maximum(box_cover(boxes, people), box_cover(people, boxes).T)
        skip[frame.frame].update(index for row, index in enumerate(left) if inside[row].max() >= SEARCH_INSIDE_COVER)
        for column, chain in enumerate(chains):
            if chain not in plain_people or any(o.frame == frame.frame for o in plain_chains[chain]):
                continue
            person_height = max(people[column, 3] - people[column, 1], 1.0)
            best, best_iou = None, GAP_MIN_IOU
            for row, index in enumerate(left):
                person = frame.persons[index]
                if person.score < config.min_score or (frame.frame, index) in taken:
                    continue
                height = max(person.box[3] - person.box[1], 1.0)
                if max(height, person_height) / min(height, person_height) > config.merge_max_size_ratio:
                    continue
                if iou[row, column] >= best_iou:
                    best, best_iou = index, iou[row, column]
            if best is not None:
                person = frame.persons[best]
                stage = MatchStage.FIRST if person.score >= config.high_score else MatchStage.LOW
                first.raw[chain].append(make_observation(frame.frame, best, chain, person, stage, config))
                taken.add((frame.frame, best))
                skip[frame.frame].add(best)
    for observations in first.raw.values():
        observations.sort(key=lambda o: o.frame)
    second = _online(frames, config, skip, first_id=max(first.raw, default=-1) + 1)
    # Plain chains stay whole; the new tracks may continue one (a child found weakly before
    # the plain search found them) or each other.
    plain_tracks = _chains(first.raw, plain_root)
    joined = merge_fragments({**plain_tracks, **second.raw}, config)
    root = {raw_id: joined[plain_root[raw_id]] for raw_id in first.raw}
    root.update({raw_id: joined[raw_id] for raw_id in second.raw})
    assigned = taken | {(o.frame, o.index) for observations in second.raw.values() for o in observations}
    # Untracked poses of a hand, a paper or a person's own outline mix nobody's keypoints with
    # the person's, and would keep the person's frames from the fit.
    overlaps: dict[tuple[int, int], set[int]] = {}
    for frame in frames:
        for index, partners in overlap_partners(frame.persons, config).items():
            if (frame.frame, index) not in assigned:
                continue
            counted = {j for j in partners if (frame.frame, j) in assigned}
            if counted:
                overlaps[(frame.frame, index)] = counted
    untracked = sorted(
        (f.frame, i) for f in frames for i, p in enumerate(f.persons) if p.score >= config.min_score and (f.frame, i) not in assigned
    )
    ignored = sum(1 for f in frames for p in f.persons if p.score < config.min_score)
    person_keys = {(o.frame, o.index) for chain in plain_people for o in plain_chains[chain]}
    person_boxes: dict[int, list[tuple[int, float]]] = {}  # frame -> (index, box height) of each plain person there
    for chain in plain_people:
        for o in plain_chains[chain]:
            person_boxes.setdefault(o.frame, []).append((o.index, o.box[3] - o.box[1]))

    def vet(chain: int, observations: list[Observation], inverted: bool) -> RejectReason | None:
        """Whether a track is too little of a person for a search this wide: too small beside
        the people in its frames (any track: its plain part saw the lowered detector's output
        too), or, holding no person of the plain search, showing a body too seldom."""
        ratios = []
        for o in observations:
            others = [h for index, h in person_boxes.get(o.frame, ()) if index != o.index]
            if others:
                ratios.append(max(o.box[2] - o.box[0], o.box[3] - o.box[1]) / max(max(others), 1.0))
        if ratios and float(np.median(ratios)) < SEARCH_MIN_SIZE_RATIO:
            return RejectReason.SEARCH_TOO_SMALL
        if any((o.frame, o.index) in person_keys for o in observations):
            return None
        if supported_count(observations, inverted) < SEARCH_MIN_SUPPORTED_SHARE * len(observations):
            return RejectReason.NO_BODY
        return None

    return _result({**first.raw, **second.raw}, root, overlaps, ignored, untracked, first.n_frames, config, vet, search=True)


def _result(
    raw: dict[int, list[Observation]],
    root: dict[int, int],
    overlaps: dict[tuple[int, int], set[int]],
    ignored: int,
    untracked: list[tuple[int, int]],
    n_frames: int,
    config: TrackConfig,
    vet: Callable[[int, list[Observation], bool], RejectReason | None] | None = None,
    search: bool = False,
) -> TrackingResult:
    """Judge, number and flag the chains of merged raw tracks (``root``: raw id -> chain);
    ``vet``: a further test of each track the judgement keeps (chain, observations, whether
    it is upside down for real), giving the reason it is no person, or None;
    ``search``: a confirmed child's search, where a fragment (fewer good frames than
    ``min_track_frames``, every overlap counted) flags nobody: a lowered detector threshold
    brings tracks of a hand or of a person's own outline that overlap the person in all their
    frames, and each would keep the person's frames from the fit though it mixes nobody's
    keypoints with theirs."""
    chains = _chains(raw, root)
    # A still image, or a clip shorter than a track's minimum, is fitted frame by frame.
    judgement = judge_tracks(chains, min(config.min_track_frames, max(n_frames, 1)))
    if vet is not None:
        by_key_all = {(o.frame, o.index): o for observations in chains.values() for o in observations}
        for chain, keys in judgement.tracks.items():
            if chain not in judgement.rejected:
                reason = vet(chain, [by_key_all[k] for k in keys], chain in judgement.inverted)
                if reason is not None:
                    judgement.rejected[chain] = reason
    by_key = {(o.frame, o.index): o for observations in chains.values() for o in observations}
    fragments_in = {chain: sum(1 for r in raw if root[r] == chain) for chain in chains}
    for weak, strong in judgement.absorbed.items():
        while strong in judgement.absorbed:
            strong = judgement.absorbed[strong]
        fragments_in[strong] += fragments_in[weak]
    kept = judgement.tracks
    overlapping_someone = every_overlap = _overlap_test(overlaps, root, judgement)
    fragments: set[int] = set()
    if search:

        def good_frames(chain: int) -> int:
            observations = [by_key[k] for k in kept[chain]]
            return sum(
                not _flags(o, overlapping_someone(chain, o), config, judgement.against_orientation(chain, o)) for o in observations
            )

        fragments = {chain for chain in kept if chain not in judgement.rejected and good_frames(chain) < config.min_track_frames}
        overlapping_someone = _overlap_test(overlaps, root, judgement, fragments)
    order = sorted(kept, key=lambda r: (min(k[0] for k in kept[r]), r))
    assignments: dict[tuple[int, int], tuple[int, frozenset[TrackFlag]]] = {}
    summaries = []
    for final_id, root_id in enumerate(order):
        observations = sorted((by_key[k] for k in kept[root_id]), key=lambda o: o.frame)
        flagged = []
        # A fragment keeps the flags it was judged one by.
        test = every_overlap if root_id in fragments else overlapping_someone
        for observation in observations:
            overlap = test(root_id, observation)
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
