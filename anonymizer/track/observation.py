"""One detection as the online tracker assigned it: the record the rest of tracking reads.

:mod:`anonymizer.track.bytetrack` makes these; the fragment merger
(:mod:`anonymizer.track.fragments`) and the judgement of which tracks are people
(:mod:`anonymizer.track.support`) read them. They live apart from the tracker so that the
judgement, which the tracker calls, need not import the tracker for its records.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import Enum


class MatchStage(str, Enum):
    FIRST = "first"  # a high-score detection matched to a confirmed or lost track
    LOW = "low"  # a low-score detection matched to a confirmed track
    TENTATIVE = "tentative"  # matched to a tentative track
    BIRTH = "birth"  # started a track


class Orientation(str, Enum):
    UPRIGHT = "upright"
    INVERTED = "inverted"
    NONE = "none"  # lying sideways, or too little seen to tell


@dataclass(frozen=True)
class Observation:
    """One detection assigned to a raw track (ids are renumbered after merging)."""

    frame: int
    index: int  # position of the detection in its frame's FrameDetections.persons
    track: int
    box: tuple[float, float, float, float]
    score: float
    confident_keypoints: int
    stage: MatchStage
    crowded: bool = False  # the track's predicted box overlapped another live track's
    crowded_with: tuple[int, ...] = ()  # those tracks' raw ids
    supported: bool = False  # shows a body, not upside down (see anonymizer.track.support.body_cues)
    face: tuple[float, float] | None = None  # mean of the confident face keypoints, px
    body: bool = False  # shows a body, whichever way up
    orientation: Orientation = Orientation.NONE
