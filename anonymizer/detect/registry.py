"""Make the detector a keypoints config names: :data:`DETECTORS` maps each frame detector's
:class:`~anonymizer.detect.config.DetectorKind` to its factory."""

from __future__ import annotations

from typing import Callable, Protocol

from anonymizer.core.errors import ConfigError
from anonymizer.detect.base import PoseDetector
from anonymizer.detect.config import DetectorKind, MediaPipeConfig, OnnxTopDownConfig


class DetectorSettings(Protocol):
    """What a factory reads. The keypoints stage's config
    (:class:`~anonymizer.keypoints.config.KeypointsConfig`) is one; it is described here, not
    imported, because that stage sits above the detectors it uses."""

    @property
    def detector(self) -> DetectorKind | str: ...
    @property
    def model_complexity(self) -> int: ...
    @property
    def min_detection_confidence(self) -> float: ...
    @property
    def min_keypoint_confidence(self) -> float: ...
    @property
    def mediapipe(self) -> MediaPipeConfig: ...
    @property
    def onnx(self) -> OnnxTopDownConfig | None: ...
    def plain(self) -> "DetectorSettings":
        """The settings of the plain detection: themselves, or, in a confirmed child's search
        (lowered ``min_detection_confidence``), the same with the plain threshold."""
        ...


def _mediapipe_multipose(config: DetectorSettings) -> PoseDetector:
    from anonymizer.detect.mediapipe_tasks import MediaPipePoseDetector

    return MediaPipePoseDetector(
        config.mediapipe,
        min_detection_confidence=config.min_detection_confidence,
        min_keypoint_confidence=config.min_keypoint_confidence,
    )


def _mediapipe_blazepose(config: DetectorSettings) -> PoseDetector:
    from anonymizer.detect.blazepose import BlazePoseDetector

    return BlazePoseDetector(
        model_complexity=config.model_complexity,
        min_detection_confidence=config.min_detection_confidence,
        min_keypoint_confidence=config.min_keypoint_confidence,
    )


def _onnx_topdown(config: DetectorSettings) -> PoseDetector:
    from anonymizer.detect.onnx_topdown import OnnxTopDownDetector

    if config.onnx is None:
        raise ConfigError("detector 'onnx-topdown' needs a [keypoints.onnx] section with the model files")
    return OnnxTopDownDetector(
        config.onnx,
        min_detection_confidence=config.min_detection_confidence,
        min_keypoint_confidence=config.min_keypoint_confidence,
    )


DETECTORS: dict[DetectorKind, Callable[[DetectorSettings], PoseDetector]] = {
    DetectorKind.MEDIAPIPE_MULTIPOSE: _mediapipe_multipose,
    DetectorKind.MEDIAPIPE_BLAZEPOSE: _mediapipe_blazepose,
    DetectorKind.ONNX_TOPDOWN: _onnx_topdown,
}


def create_detector(config: DetectorSettings) -> PoseDetector:
    """The detector ``config.detector`` names, ready to use (close it when done); where
    ``config.plain()`` has a higher threshold, a :class:`~anonymizer.detect.search.SearchDetector`
    of the plain and the lowered one.

    Raises:
        ConfigError: the name is unknown, or names the importer (which reads files, not frames).
        ModelFileError: the detector's model files are unusable.
    """
    kind = DetectorKind(config.detector)
    if kind not in DETECTORS:
        raise ConfigError(f"detector {kind.value!r} reads keypoint files; it has no frame detector")
    plain = config.plain()
    if plain.min_detection_confidence <= config.min_detection_confidence:
        return DETECTORS[kind](config)
    # A confirmed child's search: the lowered threshold's people, the plain one's where it sees only part of them.
    from anonymizer.detect.search import SearchDetector

    first = DETECTORS[kind](plain)
    try:
        return SearchDetector(first, DETECTORS[kind](config))
    except BaseException:
        first.close()
        raise
