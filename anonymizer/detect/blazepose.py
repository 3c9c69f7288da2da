"""2D keypoints with MediaPipe BlazePose's legacy single-person graph (``detector =
"mediapipe-blazepose"``; the audit re-detects with it too).

BlazePose predicts 33 landmarks per person; :data:`~anonymizer.detect.layouts.BLAZEPOSE33_TO_KEYPOINTS`
says which of them gives each point of :data:`~anonymizer.core.records.KEYPOINT_NAMES`. BlazePose
has no small toes: those points take the big toe's position with confidence 0, so they never
pull a fit.

The legacy ``mediapipe.solutions.pose`` graph finds at most one person per frame. Its two models,
``pose_detection.tflite`` and ``pose_landmark_full.tflite``, ship in the mediapipe wheel, so
nothing is downloaded.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from anonymizer.core.errors import ModelFileError
from anonymizer.core.records import Person2D
from anonymizer.detect.base import DetectorBase, check_frame
from anonymizer.detect.layouts import (  # noqa: F401 - the table and padding are re-exported
    BLAZEPOSE33_TO_KEYPOINTS,
    BOX_PADDING,
    Layout,
    map_keypoints,
    person_from_points,
)
from anonymizer.detect.native_output import native_stderr_to_log

logger = logging.getLogger(__name__)

NUM_BLAZEPOSE_LANDMARKS = 33

_MODEL_FILES = ("pose_detection/pose_detection.tflite", "pose_landmark/pose_landmark_full.tflite")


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
    pixels = landmarks * np.array([width, height, 1.0])
    return person_from_points(
        map_keypoints(pixels, Layout.BLAZEPOSE33), width, height, min_keypoint_confidence=min_keypoint_confidence
    )


class BlazePoseDetector(DetectorBase):
    """MediaPipe BlazePose on single frames (``static_image_mode``), at most one person each.

    Use as a context manager, or call :meth:`close`, to free the MediaPipe graph.

    Raises:
        ModelFileError: mediapipe cannot be imported or its bundled models are missing.
    """

    def __init__(self, *, model_complexity: int = 1, min_detection_confidence: float = 0.5, min_keypoint_confidence: float = 0.0):
        # Plain settings, as the other detectors take them: the keypoints stage's config sits a layer above.
        self.model_complexity = model_complexity
        self.min_detection_confidence = min_detection_confidence
        self.min_keypoint_confidence = min_keypoint_confidence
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
            with native_stderr_to_log(logger):
                self._pose = mp_pose.Pose(
                    static_image_mode=True,
                    model_complexity=self.model_complexity,
                    enable_segmentation=False,
                    min_detection_confidence=self.min_detection_confidence,
                )
        except (RuntimeError, ValueError, OSError) as exc:
            raise ModelFileError(modules / _MODEL_FILES[1], f"MediaPipe cannot load BlazePose ({exc})") from exc
        self._started = False
        logger.debug("BlazePose ready (model complexity %d)", self.model_complexity)

    def detect(self, frame_rgb: np.ndarray) -> list[Person2D]:
        """Persons in one frame: an empty list or one :class:`Person2D`.

        Args:
            frame_rgb: (H, W, 3) uint8 RGB.
        Returns:
            Boxes and keypoints in pixels of ``frame_rgb``.
        """
        if self._pose is None:
            raise RuntimeError("the BlazePose detector is closed")
        height, width = check_frame(frame_rgb)
        # MediaPipe reads the buffer in place and refuses strided views (flips, crops).
        if self._started:
            result = self._pose.process(np.ascontiguousarray(frame_rgb))
        else:  # the legacy graph starts its models, and logs natively, on the first frame
            with native_stderr_to_log(logger):
                result = self._pose.process(np.ascontiguousarray(frame_rgb))
            self._started = True
        if result.pose_landmarks is None:
            return []
        landmarks = np.array([(lm.x, lm.y, lm.visibility) for lm in result.pose_landmarks.landmark])
        return [landmarks_to_person(landmarks, width, height, self.min_keypoint_confidence)]

    def close(self) -> None:
        if self._pose is not None:
            self._pose.close()
            self._pose = None
