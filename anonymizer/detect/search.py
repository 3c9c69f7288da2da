"""A confirmed child's search: the lowered detector threshold's people, with the plain threshold's
person kept wherever the lowered one sees only part of them.

At a lower score threshold the person detector does not only find more people: it also reports
the people the plain threshold found with other poses. Mostly these are as good or better (on a
real clip of a toddler held by her mother the plain threshold's poses often spanned both people,
the lowered one's did not: twice the frames usable for the fit), but not always: a partial child
at the frame's edge came back as a 104 px partial pose instead of the 244 px whole one, and
BlazePose's landmark crops follow the box it scored best, so the child was lost. So the lowered
threshold runs as a second detector beside the plain one, and a plain person replaces the lowered
people that are them again (:func:`twins`) where none of those is nearly as tall
(:data:`MIN_TWIN_HEIGHT`); everyone else the lowered threshold reports is kept as it is.

Measured (``benchmarks/tracking.py --confirmed-child on``, the search's tracker): the edge child
found in 0 -> 24 of 24 frames, every other synthetic scene and the real runner unchanged, the
toddler-and-mother clip one track per person with 72 and 86 usable frames (plain people first
and only added to: 33 and 48; lowered alone: 71 and 86). Between 0.5 and 0.7 for
:data:`MIN_TWIN_HEIGHT` the figures are the same; at 0.8 the real clip gains a third track.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

from anonymizer.core.records import Person2D
from anonymizer.detect.base import DetectorBase, PoseDetector
from anonymizer.detect.similarity import box_cover, face_distance

# A lowered-threshold person lying this much inside (or around) a plain person's box is them
# again. The tracker's search takes leftovers inside a person for part of them too
# (anonymizer.track.clip's SEARCH_INSIDE_COVER).
SEARCH_OVERLAP_COVER = 0.5
# A lowered-threshold pose whose face lies within this share of a plain person's height of theirs
# is them again, however its body differs (the detector finds a person by the face).
SEARCH_SAME_FACE = 0.15
# A plain person is kept where none of their lowered twins has a box this share of their height:
# the lowered pass saw only part of them (the edge child: 0.43).
MIN_TWIN_HEIGHT = 0.6


def twins(person: Person2D, lowered: Sequence[Person2D], min_cover: float = SEARCH_OVERLAP_COVER, same_face: float = SEARCH_SAME_FACE) -> list[int]:
    """Indices of the ``lowered`` people that are ``person`` again: lying ``min_cover`` of their
    box inside theirs, or covering that much of it, or with their face within ``same_face`` of
    the person's height of theirs."""
    if not lowered:
        return []
    box = np.array([person.box], dtype=np.float64)  # (1, 4) px
    boxes = np.array([p.box for p in lowered], dtype=np.float64)  # (L, 4) px
    cover = np.maximum(box_cover(boxes, box)[:, 0], box_cover(box, boxes)[0])  # (L,)
    height = max(person.box[3] - person.box[1], 1.0)
    return [
        index
        for index, other in enumerate(lowered)
        if cover[index] >= min_cover or face_distance(other.keypoints, person.keypoints) <= same_face * height
    ]


def searched_persons(plain: Sequence[Person2D], lowered: Sequence[Person2D], min_twin_height: float = MIN_TWIN_HEIGHT) -> list[Person2D]:
    """One frame's people for a confirmed child's search: each ``plain`` person whose lowered
    twins (:func:`twins`) are all shorter than ``min_twin_height`` of them (or who has none) in
    place of those twins, then the other ``lowered`` people as they are."""
    kept: list[Person2D] = []
    replaced: set[int] = set()
    for person in plain:
        found = twins(person, lowered)
        height = person.box[3] - person.box[1]
        if not any(lowered[i].box[3] - lowered[i].box[1] >= min_twin_height * height for i in found):
            kept.append(person)
            replaced.update(found)
    return [*kept, *(p for i, p in enumerate(lowered) if i not in replaced)]


class SearchDetector(DetectorBase):
    """Runs ``plain`` then ``lowered`` on each frame and returns :func:`searched_persons` of the
    two. Owns both detectors."""

    def __init__(self, plain: PoseDetector, lowered: PoseDetector):
        self.plain = plain
        self.lowered = lowered

    def detect(self, frame_rgb: np.ndarray) -> list[Person2D]:
        self._require_open()
        return searched_persons(self.plain.detect(frame_rgb), self.lowered.detect(frame_rgb))

    def reset(self) -> None:
        """Forget the previous frame in both detectors (between clips), where they remember one."""
        for detector in (self.plain, self.lowered):
            reset = getattr(detector, "reset", None)
            if reset is not None:
                reset()

    def close(self) -> None:
        try:
            self.plain.close()
        finally:
            self.lowered.close()
            super().close()
