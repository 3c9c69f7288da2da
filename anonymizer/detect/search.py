"""A confirmed child's search: the plain detector's people, plus those only a lowered threshold finds.

At a lower score threshold the person detector does not only find more people: it also reports
people the plain threshold found with other poses (a partial child at the frame's edge comes back
as a 104 px partial pose instead of the 244 px whole one, and BlazePose's landmark crops follow
the box it scored best). So the lowered threshold runs as a second detector beside the plain
one, and its people only add to the plain detector's: every plain person is kept as it is, and a
lowered-threshold person is added only where it overlaps no plain person.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

from anonymizer.core.records import Person2D
from anonymizer.detect.base import DetectorBase, PoseDetector
from anonymizer.detect.similarity import box_cover, face_distance

# A lowered-threshold person lying this much inside (or around) a plain person's box is taken for
# them again. The tracker's search skips such leftovers too (anonymizer.track.clip's
# SEARCH_INSIDE_COVER), so dropping them here loses nothing it would use.
SEARCH_OVERLAP_COVER = 0.5
# A lowered-threshold pose whose face lies within this share of a plain person's height of theirs
# is them again, however its body differs (the detector finds a person by the face).
SEARCH_SAME_FACE = 0.15


def added_persons(
    plain: Sequence[Person2D], lowered: Sequence[Person2D], min_cover: float = SEARCH_OVERLAP_COVER, same_face: float = SEARCH_SAME_FACE
) -> list[Person2D]:
    """The ``lowered`` people that overlap none of ``plain``: lying less than ``min_cover`` of
    their box inside each plain person's box, covering less than that of it, and with their face
    further than ``same_face`` of that person's height from theirs."""
    if not plain or not lowered:
        return list(lowered)
    people = np.array([p.box for p in plain], dtype=np.float64)  # (P, 4) px
    boxes = np.array([p.box for p in lowered], dtype=np.float64)  # (L, 4) px
    overlap = np.maximum(box_cover(boxes, people), box_cover(people, boxes).T)  # (L, P)
    heights = np.maximum(people[:, 3] - people[:, 1], 1.0)  # (P,) px
    added = []
    for person, row in zip(lowered, overlap):
        faces = np.array([face_distance(person.keypoints, p.keypoints) for p in plain])  # (P,) px
        if row.max() < min_cover and not (faces <= same_face * heights).any():
            added.append(person)
    return added


class AddingDetector(DetectorBase):
    """Runs ``plain`` then ``lowered`` on each frame; returns plain's people as they are, then the
    lowered detector's that overlap none of them (:func:`added_persons`). Owns both detectors."""

    def __init__(self, plain: PoseDetector, lowered: PoseDetector):
        self.plain = plain
        self.lowered = lowered

    def detect(self, frame_rgb: np.ndarray) -> list[Person2D]:
        self._require_open()
        found = self.plain.detect(frame_rgb)
        return [*found, *added_persons(found, self.lowered.detect(frame_rgb))]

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
