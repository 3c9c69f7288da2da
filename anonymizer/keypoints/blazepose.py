"""2D keypoints with MediaPipe BlazePose, mapped onto the project's 23-point layout.

BlazePose predicts 33 landmarks per person; :data:`BLAZEPOSE33_TO_KEYPOINTS` says which of them
gives each point of :data:`~anonymizer.core.records.KEYPOINT_NAMES`. BlazePose has no small toes:
those points take the big toe's position with confidence 0, so they never pull a fit.

The legacy ``mediapipe.solutions.pose`` graph finds at most one person per frame. Its two models,
``pose_detection.tflite`` and ``pose_landmark_full.tflite``, ship in the mediapipe wheel, so
nothing is downloaded.
"""

from __future__ import annotations

import logging
from pathlib import Path
from types import TracebackType

import numpy as np

from anonymizer.core.errors import ModelFileError
from anonymizer.core.records import COCO17, KEYPOINT_NAMES, NUM_KEYPOINTS, Person2D
from anonymizer.keypoints.config import KeypointsConfig

logger = logging.getLogger(__name__)

NUM_BLAZEPOSE_LANDMARKS = 33

# For each of KEYPOINT_NAMES, the BlazePose landmark it comes from; None where BlazePose has none.
BLAZEPOSE33_TO_KEYPOINTS: tuple[int | None, ...] = (
    0,  # nose
    2, 5,  # left_eye, right_eye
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

# Keypoints without a BlazePose landmark, and the keypoint whose position they take.
_STAND_INS = {
    KEYPOINT_NAMES.index("left_small_toe"): KEYPOINT_NAMES.index("left_big_toe"),
    KEYPOINT_NAMES.index("right_small_toe"): KEYPOINT_NAMES.index("right_big_toe"),
}
# Keypoints at least this confident span the person's box.
BOX_MIN_CONFIDENCE = 0.5
# Each side of the box is pushed out by this fraction of the box's width or height.
BOX_PADDING = 0.1

_MODEL_FILES = ("pose_detection/pose_detection.tflite", "pose_landmark/pose_landmark_full.tflite")

assert len(BLAZEPOSE33_TO_KEYPOINTS) == NUM_KEYPOINTS


def landmarks_to_person(
    landmarks: np.ndarray, width: int, height: int, min_keypoint_confidence: float = 0.0
) -> Person2D:
    """One person from BlazePose's landmarks.

    Args:
        landmarks: (33, 3) of (x, y, visibility), x and y normalised to the image (0-1).
        width, height: image size in pixels.
        min_keypoint_confidence: confidences below this become 0.
    Returns:
        A :class:`Person2D` with pixel keypoints, confidence = visibility clipped to [0, 1], score
        = mean confidence of the COCO-17 points, and a box around the confident keypoints padded
        by :data:`BOX_PADDING` on each side and clipped to the image.
    """
    landmarks = np.asarray(landmarks, dtype=np.float64)
    if landmarks.shape != (NUM_BLAZEPOSE_LANDMARKS, 3):
        raise ValueError(f"expected (33, 3) landmarks, got {landmarks.shape}")
    points = np.zeros((NUM_KEYPOINTS, 3))  # (23, 3) x px, y px, confidence
    for k, source in enumerate(BLAZEPOSE33_TO_KEYPOINTS):
        if source is not None:
            x, y, visibility = landmarks[source]
            points[k] = (x * width, y * height, min(max(visibility, 0.0), 1.0))
    for k, stand_in in _STAND_INS.items():
        points[k, :2] = points[stand_in, :2]
    points[points[:, 2] < min_keypoint_confidence, 2] = 0.0

    confident = points[points[:, 2] >= max(BOX_MIN_CONFIDENCE, min_keypoint_confidence)]
    span = confident if len(confident) >= 2 else points
    x0, y0 = span[:, :2].min(0)
    x1, y1 = span[:, :2].max(0)
    pad_x, pad_y = BOX_PADDING * (x1 - x0), BOX_PADDING * (y1 - y0)
    box = (
        float(np.clip(x0 - pad_x, 0, width)),
        float(np.clip(y0 - pad_y, 0, height)),
        float(np.clip(x1 + pad_x, 0, width)),
        float(np.clip(y1 + pad_y, 0, height)),
    )
    return Person2D(
        box=box,
        score=float(points[COCO17, 2].mean()),
        keypoints=[(float(x), float(y), float(c)) for x, y, c in points],
    )


class BlazePoseDetector:
    """MediaPipe BlazePose on single frames (``static_image_mode``), at most one person each.

    Use as a context manager, or call :meth:`close`, to free the MediaPipe graph.

    Raises:
        ModelFileError: mediapipe cannot be imported or its bundled models are missing.
    """

    def __init__(self, config: KeypointsConfig | None = None):
        self.config = config or KeypointsConfig()
        try:
            import mediapipe
            from mediapipe.python.solutions import pose as mp_pose
        except ImportError as exc:
            raise ModelFileError("mediapipe", f"mediapipe cannot be imported ({exc})") from exc
        modules = Path(mediapipe.__file__).parent / "modules"
        for name in _MODEL_FILES:
            # Checked here because mediapipe would try to download a missing model.
            if not (modules / name).is_file():
                raise ModelFileError(modules / name, "BlazePose model missing from the mediapipe wheel")
        try:
            self._pose = mp_pose.Pose(
                static_image_mode=True,
                model_complexity=self.config.model_complexity,
                enable_segmentation=False,
                min_detection_confidence=self.config.min_detection_confidence,
            )
        except (RuntimeError, ValueError, OSError) as exc:
            raise ModelFileError(modules / _MODEL_FILES[1], f"MediaPipe cannot load BlazePose ({exc})") from exc
        logger.debug("BlazePose ready (model complexity %d)", self.config.model_complexity)

    def detect(self, frame_rgb: np.ndarray) -> list[Person2D]:
        """Persons in one frame: an empty list or one :class:`Person2D`.

        Args:
            frame_rgb: (H, W, 3) uint8 RGB.
        Returns:
            Boxes and keypoints in pixels of ``frame_rgb``.
        """
        if self._pose is None:
            raise RuntimeError("the BlazePose detector is closed")
        if frame_rgb.ndim != 3 or frame_rgb.shape[2] != 3 or frame_rgb.dtype != np.uint8:
            raise ValueError(f"expected an (H, W, 3) uint8 RGB frame, got {frame_rgb.shape} {frame_rgb.dtype}")
        height, width = frame_rgb.shape[:2]
        # MediaPipe reads the buffer in place and refuses strided views (flips, crops).
        result = self._pose.process(np.ascontiguousarray(frame_rgb))
        if result.pose_landmarks is None:
            return []
        landmarks = np.array([(lm.x, lm.y, lm.visibility) for lm in result.pose_landmarks.landmark])
        return [landmarks_to_person(landmarks, width, height, self.config.min_keypoint_confidence)]

    def close(self) -> None:
        if self._pose is not None:
            self._pose.close()
            self._pose = None

    def __enter__(self) -> "BlazePoseDetector":
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        traceback: TracebackType | None,
    ) -> None:
        self.close()
