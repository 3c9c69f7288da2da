"""Configuration of the keypoints stage: which detector runs, and its settings."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

from anonymizer.detect.config import DetectorKind, ImportConfig, MediaPipeConfig, OnnxTopDownConfig


class KeypointsConfig(BaseModel):
    """Which 2D keypoint detector runs, and how its output is filtered.

    ``mediapipe-multipose`` (default) finds several people per frame; ``mediapipe-blazepose`` is
    the legacy single-person graph; ``onnx-topdown`` needs ``[keypoints.onnx]`` with local model
    files; ``import`` reads keypoints computed elsewhere from a file beside each source
    (``[keypoints.precomputed]``).
    """

    model_config = ConfigDict(frozen=True, extra="forbid")

    detector: DetectorKind = DetectorKind.MEDIAPIPE_MULTIPOSE
    # The mediapipe wheel ships only pose_landmark_full.tflite (complexity 1); 0 and 2 download.
    model_complexity: Literal[1] = 1
    min_detection_confidence: float = Field(
        default=0.5, ge=0, le=1, description="a person is reported only above this detector score"
    )
    min_keypoint_confidence: float = Field(
        default=0.0, ge=0, le=1, description="keypoint confidences below this are set to 0"
    )
    confirmed_child_detection_confidence: float = Field(
        default=0.3,
        ge=0,
        le=1,
        description="min_detection_confidence in a session the steward's roster confirms a child in: "
        "a small, lying or dimly lit child scores low with the person detector (the tracker's body support still judges what it finds)",
    )
    mediapipe: MediaPipeConfig = MediaPipeConfig()
    onnx: OnnxTopDownConfig | None = None
    precomputed: ImportConfig | None = None

    @model_validator(mode="after")
    def _sections_match_detector(self) -> "KeypointsConfig":
        if self.detector == DetectorKind.ONNX_TOPDOWN and self.onnx is None:
            raise ValueError("detector 'onnx-topdown' needs [keypoints.onnx] with detector_model and pose_model")
        return self

    def for_confirmed_child(self) -> "KeypointsConfig":
        """This config with the lower of ``min_detection_confidence`` and
        ``confirmed_child_detection_confidence``: a :class:`ConfirmedChildKeypointsConfig`, whose
        detector adds the lowered threshold's people to the plain one's (itself when that
        lowers nothing)."""
        plain = self.plain()
        lowered = min(self.min_detection_confidence, self.confirmed_child_detection_confidence)
        if lowered >= plain.min_detection_confidence:
            return plain
        return ConfirmedChildKeypointsConfig.model_validate(
            {**plain.model_dump(), "min_detection_confidence": lowered, "plain_detection_confidence": plain.min_detection_confidence}
        )

    def plain(self) -> "KeypointsConfig":
        """The config of the plain detection: itself (a confirmed child's config restores its
        plain threshold)."""
        return self

    @property
    def import_config(self) -> ImportConfig:
        """The importer's settings (defaults when ``[keypoints.precomputed]`` is absent)."""
        return self.precomputed or ImportConfig()


class ConfirmedChildKeypointsConfig(KeypointsConfig):
    """A keypoints unit's config in a session the steward confirms a child in (made only by
    :meth:`KeypointsConfig.for_confirmed_child`, never read from a pipeline file).

    Its detector (:func:`anonymizer.detect.registry.create_detector`) runs the plain threshold
    the lowered ``min_detection_confidence`` beside the plain ``plain_detection_confidence`` and
    keeps the lowered threshold's people, except where it sees only part of a plain person (see
    :mod:`anonymizer.detect.search`): at the lowered threshold the detector reports the plain
    people with other poses, mostly better, sometimes only a part of them.
    Its own type rather than a field of :class:`KeypointsConfig` because the pipeline file has no
    say in it; its fields still key the unit, apart from the plain one's.
    """

    plain_detection_confidence: float = Field(ge=0, le=1, description="the threshold of the first, plain detection")

    @model_validator(mode="after")
    def _lowered_below_plain(self) -> "ConfirmedChildKeypointsConfig":
        if not self.min_detection_confidence < self.plain_detection_confidence:
            raise ValueError("min_detection_confidence must be below plain_detection_confidence")
        return self

    def plain(self) -> KeypointsConfig:
        values = {**self.model_dump(exclude={"plain_detection_confidence"}), "min_detection_confidence": self.plain_detection_confidence}
        return KeypointsConfig.model_validate(values)
