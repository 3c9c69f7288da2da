"""Stick-figure people for the tracking tests: 23 keypoints laid out in a box."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from anonymizer.core.records import Person2D

# A stick figure's 23 keypoints, relative to its box (0-1 across, 0-1 down); the first five are the face.
STICK_FIGURE = np.array(
    [[0.5, 0.08], [0.45, 0.06], [0.55, 0.06], [0.4, 0.08], [0.6, 0.08],
     [0.3, 0.2], [0.7, 0.2], [0.2, 0.35], [0.8, 0.35], [0.15, 0.5], [0.85, 0.5],
     [0.38, 0.52], [0.62, 0.52], [0.37, 0.75], [0.63, 0.75], [0.36, 0.95], [0.64, 0.95],
     [0.33, 1.0], [0.67, 1.0], [0.3, 0.99], [0.7, 0.99], [0.38, 0.97], [0.62, 0.97]]
)  # fmt: skip


@dataclass
class Truth:
    """One true person in one frame, as the tracking scores read it
    (:class:`anonymizer.track.evaluation.TruePerson`)."""

    person: int
    keypoints_px: np.ndarray
    box: tuple[float, float, float, float]
    visible_fraction: float = 1.0


def stick_person(box, score: float = 0.9, confidence: float = 0.9) -> Person2D:
    """A detection of the stick figure filling ``box`` (x0, y0, x1, y1 pixels)."""
    x0, y0, x1, y1 = map(float, box)
    points = [(x0 + u * (x1 - x0), y0 + v * (y1 - y0), confidence) for u, v in STICK_FIGURE]
    return Person2D(box=(x0, y0, x1, y1), score=score, keypoints=points)


def figure_points(box, confidence: float = 0.9, turn_deg: float = 0.0) -> np.ndarray:
    """(23, 3) stick-figure keypoints filling ``box``, turned by ``turn_deg`` about its centre
    (90 or 270: lying on its side of the image; 180: upside down)."""
    x0, y0, x1, y1 = map(float, box)
    centre = np.array([(x0 + x1) / 2, (y0 + y1) / 2])
    # Laid out upright in a box of the turned one's size, then turned into place.
    upright_w, upright_h = (y1 - y0, x1 - x0) if turn_deg % 180 == 90 else (x1 - x0, y1 - y0)
    xy = (STICK_FIGURE - 0.5) * (upright_w, upright_h)
    angle = np.radians(-turn_deg)
    rotation = np.array([[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]])
    xy = xy @ rotation.T + centre
    return np.column_stack([xy, np.full(len(xy), confidence)])


def person_from(points: np.ndarray, box=None, score: float = 0.9) -> Person2D:
    """A detection of ``points`` ((23, 3) px and confidence), boxed by ``box`` or by their span."""
    points = np.asarray(points, dtype=np.float64)
    if box is None:
        box = (*points[:, :2].min(0), *points[:, :2].max(0))
    return Person2D(box=tuple(map(float, box)), score=score, keypoints=[tuple(map(float, p)) for p in points])
