"""Stick-figure people for the tracking tests: 23 keypoints laid out in a box."""

from __future__ import annotations

import numpy as np

from anonymizer.core.records import Person2D

# A stick figure's 23 keypoints, relative to its box (0-1 across, 0-1 down); the first five are the face.
STICK_FIGURE = np.array(
    [[0.5, 0.08], [0.45, 0.06], [0.55, 0.06], [0.4, 0.08], [0.6, 0.08],
     [0.3, 0.2], [0.7, 0.2], [0.2, 0.35], [0.8, 0.35], [0.15, 0.5], [0.85, 0.5],
     [0.38, 0.52], [0.62, 0.52], [0.37, 0.75], [0.63, 0.75], [0.36, 0.95], [0.64, 0.95],
     [0.33, 1.0], [0.67, 1.0], [0.3, 0.99], [0.7, 0.99], [0.38, 0.97], [0.62, 0.97]]
)  # fmt: skip


def stick_person(box, score: float = 0.9, confidence: float = 0.9) -> Person2D:
    """A detection of the stick figure filling ``box`` (x0, y0, x1, y1 pixels)."""
    x0, y0, x1, y1 = map(float, box)
    points = [(x0 + u * (x1 - x0), y0 + v * (y1 - y0), confidence) for u, v in STICK_FIGURE]
    return Person2D(box=(x0, y0, x1, y1), score=score, keypoints=points)
