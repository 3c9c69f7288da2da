"""Scoring tracks against ground truth: MOTA, IDF1, identity switches, fragments, false tracks.

Used by ``tests/integration/test_tracking.py`` and ``benchmarks/tracking.py``; needs the ``test``
extra (``motmetrics``), imported only when scoring. A tracked person matches a true one by
keypoints (OKS >= :data:`MIN_OKS`, as pose-tracking benchmarks do); a true person counts (can
be missed) where more than :data:`COUNTED_VISIBLE` of them shows, and "found" is scored where
more than :data:`FOUND_VISIBLE` shows.

Beyond what ``motmetrics`` reports:

* **fragments per person**: track ids a true person was matched to over the clip (1 is right);
* **false tracks**: tracks written for the fit whose observations match a true person in fewer
  than half of their frames (a pose on someone's head, a phantom beside a child);
* **double frames**: (frame, person) pairs where two tracks both match one true person, i.e.
  two meshes drawn on one child.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from typing import Protocol, Sequence

import numpy as np

from anonymizer.core.records import TrackedFrame
from anonymizer.detect.similarity import oks

MIN_OKS = 0.5
COUNTED_VISIBLE = 0.2
FOUND_VISIBLE = 0.5


class TruePerson(Protocol):
    """One true person in one frame (as :class:`anonymizer.demo.scene.PersonTruth`)."""

    person: int
    keypoints_px: np.ndarray  # (23, 2) pixels
    box: tuple[float, float, float, float]
    visible_fraction: float


def oks_to_truth(people: Sequence[TruePerson], keypoints: np.ndarray) -> np.ndarray:
    """(P,) OKS of one detection's (23, 3) keypoints against each true person of its frame."""
    if not len(people):
        return np.zeros(0)
    truth = np.array([np.column_stack([p.keypoints_px, np.ones(len(p.keypoints_px))]) for p in people])
    area = np.array([(p.box[2] - p.box[0]) * (p.box[3] - p.box[1]) for p in people])
    return oks(truth, np.asarray(keypoints, dtype=np.float64)[None], area)[:, 0]


def mot_accumulator(truth: Sequence[Sequence[TruePerson]], tracked: Sequence[TrackedFrame]):
    """A ``motmetrics.MOTAccumulator`` of a clip: per frame, the true people more than
    :data:`COUNTED_VISIBLE` visible against the tracked persons, distance ``1 - OKS`` (pairs
    under :data:`MIN_OKS` cannot match)."""
    import motmetrics

    accumulator = motmetrics.MOTAccumulator(auto_id=False)
    for people, frame in zip(truth, tracked):
        shown = [p for p in people if p.visible_fraction > COUNTED_VISIBLE]
        distance = np.full((len(shown), len(frame.persons)), np.nan)
        for j, t in enumerate(frame.persons):
            if shown:
                similarity = oks_to_truth(shown, np.asarray(t.person.keypoints))
                distance[:, j] = np.where(similarity >= MIN_OKS, 1.0 - similarity, np.nan)
        accumulator.update([p.person for p in shown], [t.track_id for t in frame.persons], distance, frameid=frame.frame)
    return accumulator


@dataclass(frozen=True)
class ClipScores:
    mota: float
    idf1: float
    id_switches: int
    misses: int
    false_positives: int
    fragments_per_person: dict[int, int]  # true person -> track ids it was matched to
    false_tracks: int
    double_frames: int
    found_share: dict[int, float]  # true person -> share of its frames more than half visible (else counted) where it is matched
    tracks: int  # tracks written


def score_clip(truth: Sequence[Sequence[TruePerson]], tracked: Sequence[TrackedFrame]) -> ClipScores:
    """Score one clip's tracked frames against its ground truth (same frames, same order)."""
    import motmetrics

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # motmetrics' pandas idioms warn under pandas 3
        accumulator = mot_accumulator(truth, tracked)
        row = motmetrics.metrics.create().compute(
            accumulator, metrics=["mota", "idf1", "num_switches", "num_misses", "num_false_positives"], name="clip"
        ).iloc[0]
        events = accumulator.mot_events
    matched = events[events.Type.isin(["MATCH", "SWITCH"])]
    people = sorted({p.person for frame in truth for p in frame})
    fragments, found = {}, {}
    for person in people:
        mine = matched[matched.OId == person]
        fragments[person] = len(set(mine.HId))
        shown = {f.frame for f, frame_people in zip(tracked, truth) for p in frame_people if p.person == person and p.visible_fraction > FOUND_VISIBLE}
        if not shown:  # never half in view (a child at the frame's edge): wherever it counts
            shown = {f.frame for f, frame_people in zip(tracked, truth) for p in frame_people if p.person == person and p.visible_fraction > COUNTED_VISIBLE}
        found_in = set(mine.index.get_level_values(0))
        found[person] = float(np.mean([f in found_in for f in shown])) if shown else float("nan")
    # Matches by OKS alone, not one-to-one: who each observation could be.
    hits: dict[int, list[bool]] = {}
    double = 0
    for frame_people, frame in zip(truth, tracked):
        shown = [p for p in frame_people if p.visible_fraction > COUNTED_VISIBLE]
        claimed = np.zeros(len(frame_people), int)
        for t in frame.persons:
            similarity = oks_to_truth(frame_people, np.asarray(t.person.keypoints))
            hits.setdefault(t.track_id, []).append(bool(len(similarity) and similarity.max() >= MIN_OKS))
            if len(similarity) and similarity.max() >= MIN_OKS:
                claimed[int(np.argmax(similarity))] += 1
        double += int(sum(c > 1 for c, p in zip(claimed, frame_people) if p in shown))
    false_tracks = sum(1 for h in hits.values() if np.mean(h) < 0.5)
    return ClipScores(
        mota=float(row["mota"]),
        idf1=float(row["idf1"]),
        id_switches=int(row["num_switches"]),
        misses=int(row["num_misses"]),
        false_positives=int(row["num_false_positives"]),
        fragments_per_person=fragments,
        false_tracks=false_tracks,
        double_frames=double,
        found_share=found,
        tracks=len(hits),
    )
