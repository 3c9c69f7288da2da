"""Keypoint layouts of other tools, mapped onto the project's 23 points.

Each table gives, for every name of :data:`~anonymizer.core.records.KEYPOINT_NAMES` in order, the
index of the source layout's keypoint it comes from, or None where the layout has none. A point
without a source takes the position of a stand-in (toes and heel: the big toe, else the ankle of
the same side) with confidence 0, so it is never drawn from nowhere and never pulls a fit.

Confidences are kept per keypoint, the face points' too: the AionHMR paper keeps training samples
whose face-keypoint confidence exceeds 0.7, which :func:`face_confidence` reads back.

Layouts:

* ``blazepose33``: MediaPipe BlazePose's 33 landmarks (no small toes).
* ``coco17``: COCO body keypoints (no feet).
* ``coco_wholebody133``: COCO-WholeBody: COCO-17, then six foot points (left big toe, left small
  toe, left heel, right big toe, right small toe, right heel), then face and hands.
* ``halpe26``: Halpe / RTMPose body-7 "halpe26": COCO-17, head, neck, hip, then the six foot points
  in the project's own order.
* ``body25``: OpenPose BODY_25 (nose, neck, right arm, left arm, mid hip, right leg, left leg,
  eyes, ears, left foot, right foot).
"""

from __future__ import annotations

from enum import Enum

import numpy as np

from anonymizer.core.records import COCO17, FACE_KEYPOINTS, KEYPOINT_NAMES, NUM_KEYPOINTS, Person2D


class Layout(str, Enum):
    BLAZEPOSE33 = "blazepose33"
    COCO17 = "coco17"
    COCO_WHOLEBODY133 = "coco_wholebody133"
    HALPE26 = "halpe26"
    BODY25 = "body25"


LAYOUT_SIZES: dict[Layout, int] = {
    Layout.BLAZEPOSE33: 33,
    Layout.COCO17: 17,
    Layout.COCO_WHOLEBODY133: 133,
    Layout.HALPE26: 26,
    Layout.BODY25: 25,
}

_COCO17_IDENTITY = tuple(range(17))

BLAZEPOSE33_TO_KEYPOINTS: tuple[int | None, ...] = (
    0,  # nose
    2, 5,  # left_eye, right_eye (BlazePose eye centres)
    7, 8,  # left_ear, right_ear
    11, 12,  # left_shoulder, right_shoulder
    13, 14,  # left_elbow, right_elbow
    15, 16,  # left_wrist, right_wrist
    23, 24,  # left_hip, right_hip
    25, 26,  # left_knee, right_knee
    27, 28,  # left_ankle, right_ankle
    31, 32,  # left_big_toe, right_big_toe (BlazePose foot_index)
    None, None,  # left_small_toe, right_small_toe
    29, 30,  # left_heel, right_heel
)  # fmt: skip

COCO17_TO_KEYPOINTS: tuple[int | None, ...] = _COCO17_IDENTITY + (None,) * 6

COCO_WHOLEBODY133_TO_KEYPOINTS: tuple[int | None, ...] = _COCO17_IDENTITY + (
    17, 20,  # left_big_toe, right_big_toe
    18, 21,  # left_small_toe, right_small_toe
    19, 22,  # left_heel, right_heel
)  # fmt: skip

HALPE26_TO_KEYPOINTS: tuple[int | None, ...] = _COCO17_IDENTITY + (20, 21, 22, 23, 24, 25)

BODY25_TO_KEYPOINTS: tuple[int | None, ...] = (
    0,  # nose
    16, 15,  # left_eye, right_eye
    18, 17,  # left_ear, right_ear
    5, 2,  # left_shoulder, right_shoulder
    6, 3,  # left_elbow, right_elbow
    7, 4,  # left_wrist, right_wrist
    12, 9,  # left_hip, right_hip
    13, 10,  # left_knee, right_knee
    14, 11,  # left_ankle, right_ankle
    19, 22,  # left_big_toe, right_big_toe
    20, 23,  # left_small_toe, right_small_toe
    21, 24,  # left_heel, right_heel
)  # fmt: skip

TABLES: dict[Layout, tuple[int | None, ...]] = {
    Layout.BLAZEPOSE33: BLAZEPOSE33_TO_KEYPOINTS,
    Layout.COCO17: COCO17_TO_KEYPOINTS,
    Layout.COCO_WHOLEBODY133: COCO_WHOLEBODY133_TO_KEYPOINTS,
    Layout.HALPE26: HALPE26_TO_KEYPOINTS,
    Layout.BODY25: BODY25_TO_KEYPOINTS,
}

# For each foot point, the points whose position it borrows when its layout lacks it, in order.
_STAND_INS: dict[int, tuple[int, ...]] = {}
for _side in ("left", "right"):
    _big, _ankle = KEYPOINT_NAMES.index(f"{_side}_big_toe"), KEYPOINT_NAMES.index(f"{_side}_ankle")
    _STAND_INS[_big] = (_ankle,)
    _STAND_INS[KEYPOINT_NAMES.index(f"{_side}_small_toe")] = (_big, _ankle)
    _STAND_INS[KEYPOINT_NAMES.index(f"{_side}_heel")] = (_ankle,)

# Keypoints at least this confident span a person's box.
BOX_MIN_CONFIDENCE = 0.5
# Each side of the box is pushed out by this fraction of the box's width or height.
BOX_PADDING = 0.1

for _table in TABLES.values():
    assert len(_table) == NUM_KEYPOINTS


def map_keypoints(points: np.ndarray, layout: Layout | str) -> np.ndarray:
    """Source-layout keypoints -> the project's 23.

    Args:
        points: (N, 3) of (x px, y px, confidence) in ``layout``'s order, N its size.
        layout: the source layout.
    Returns:
        (23, 3) float64 in KEYPOINT_NAMES order; confidences clipped to [0, 1]; points the layout
        lacks sit on their stand-in with confidence 0.
    Raises:
        ValueError: ``points`` has the wrong shape.
    """
    layout = Layout(layout)
    points = np.asarray(points, dtype=np.float64)
    expected = LAYOUT_SIZES[layout]
    if points.shape != (expected, 3):
        raise ValueError(f"{layout.value} keypoints must be ({expected}, 3), got {points.shape}")
    out = np.zeros((NUM_KEYPOINTS, 3))
    missing = []
    for k, source in enumerate(TABLES[layout]):
        if source is None:
            missing.append(k)
        else:
            out[k] = points[source]
    out[:, 2] = np.clip(np.nan_to_num(out[:, 2], nan=0.0), 0.0, 1.0)
    for k in missing:
        for stand_in in _STAND_INS[k]:
            if stand_in not in missing or out[stand_in, 2] > 0:
                out[k, :2] = out[stand_in, :2]
                break
    return out


def keypoint_box(points: np.ndarray, width: int, height: int, min_confidence: float = BOX_MIN_CONFIDENCE) -> tuple[float, float, float, float]:
    """Box around a person's keypoints, padded by :data:`BOX_PADDING` per side, clipped to the image.

    Args:
        points: (23, 3) pixels and confidence.
        width, height: image size in pixels.
        min_confidence: keypoints at least this confident span the box; with fewer than two,
            every keypoint with confidence > 0 does, else every keypoint.
    """
    confident = points[points[:, 2] >= min_confidence]
    if len(confident) < 2:
        confident = points[points[:, 2] > 0]
    span = confident if len(confident) >= 2 else points
    x0, y0 = span[:, :2].min(0)
    x1, y1 = span[:, :2].max(0)
    pad_x, pad_y = BOX_PADDING * (x1 - x0), BOX_PADDING * (y1 - y0)
    return (
        float(np.clip(x0 - pad_x, 0, width)),
        float(np.clip(y0 - pad_y, 0, height)),
        float(np.clip(x1 + pad_x, 0, width)),
        float(np.clip(y1 + pad_y, 0, height)),
    )


def person_from_points(
    points: np.ndarray,
    width: int,
    height: int,
    *,
    score: float | None = None,
    box: tuple[float, float, float, float] | None = None,
    min_keypoint_confidence: float = 0.0,
) -> Person2D:
    """A :class:`Person2D` from (23, 3) keypoints.

    Args:
        points: (23, 3) pixels and confidence in KEYPOINT_NAMES order.
        width, height: image size in pixels.
        score: person score; default the mean confidence of the COCO-17 points.
        box: x0, y0, x1, y1 pixels; default :func:`keypoint_box`.
        min_keypoint_confidence: confidences below this become 0.
    """
    points = np.array(points, dtype=np.float64)
    points[:, 2] = np.clip(points[:, 2], 0.0, 1.0)
    points[points[:, 2] < min_keypoint_confidence, 2] = 0.0
    if box is None:
        box = keypoint_box(points, width, height, max(BOX_MIN_CONFIDENCE, min_keypoint_confidence))
    if score is None:
        score = float(points[COCO17, 2].mean())
    return Person2D(
        box=tuple(float(v) for v in box),
        score=float(min(max(score, 0.0), 1.0)),
        keypoints=[(float(x), float(y), float(c)) for x, y, c in points],
    )


def face_confidence(person: Person2D) -> float:
    """Mean confidence of the five face keypoints (nose, eyes, ears), 0-1.

    The AionHMR paper keeps a training sample when its face-keypoint confidence exceeds 0.7. The
    mean, not the minimum, so that a face seen in profile (one ear hidden) can still pass.
    """
    return float(np.mean([person.keypoints[k][2] for k in FACE_KEYPOINTS]))
