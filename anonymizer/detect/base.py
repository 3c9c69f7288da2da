"""The one small interface every keypoint detector implements, and a fake that replays results.

A detector turns one RGB frame into the people it sees. Implementations:

* :class:`~anonymizer.detect.mediapipe_tasks.MediaPipePoseDetector` (default): MediaPipe Tasks
  PoseLandmarker, several people per frame, from the models shipped in the mediapipe wheel.
* :class:`~anonymizer.detect.onnx_topdown.OnnxTopDownDetector`: an ONNX person detector plus an
  ONNX top-down pose model (ViTPose, RTMPose), both from local files.
* :class:`~anonymizer.detect.blazepose.BlazePoseDetector`: the legacy single-person graph.
* :class:`FakeDetector`: replays given detections (tests, and pipelines fed precomputed keypoints
  through :mod:`anonymizer.detect.importers`).

Every detector is a context manager; :meth:`close` frees its model and is idempotent.
"""

from __future__ import annotations

from types import TracebackType
from typing import Mapping, Protocol, Sequence, runtime_checkable

import numpy as np

from anonymizer.core.records import Person2D


@runtime_checkable
class PoseDetector(Protocol):
    """People in one frame."""

    def detect(self, frame_rgb: np.ndarray) -> list[Person2D]:
        """Args: frame_rgb: (H, W, 3) uint8 RGB. Returns: boxes and keypoints in its pixels."""
        ...

    def close(self) -> None: ...


def check_frame(frame_rgb: np.ndarray) -> tuple[int, int]:
    """(height, width) of a valid frame.

    Raises:
        ValueError: not an (H, W, 3) uint8 array.
    """
    if not isinstance(frame_rgb, np.ndarray) or frame_rgb.ndim != 3 or frame_rgb.shape[2] != 3 or frame_rgb.dtype != np.uint8:
        shape = getattr(frame_rgb, "shape", None)
        dtype = getattr(frame_rgb, "dtype", None)
        raise ValueError(f"expected an (H, W, 3) uint8 RGB frame, got {shape} {dtype}")
    return int(frame_rgb.shape[0]), int(frame_rgb.shape[1])


class DetectorBase:
    """Context-manager plumbing shared by the detectors."""

    _closed = False

    def detect(self, frame_rgb: np.ndarray) -> list[Person2D]:
        raise NotImplementedError

    def _require_open(self) -> None:
        if self._closed:
            raise RuntimeError(f"the {type(self).__name__} is closed")

    def close(self) -> None:
        self._closed = True

    def __enter__(self):
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        traceback: TracebackType | None,
    ) -> None:
        self.close()


class FakeDetector(DetectorBase):
    """Replays detections: call ``i`` returns ``results[i]`` (a sequence) or ``results.get(i, [])``.

    Frames are still checked like a real detector checks them, so a caller that passes a bad frame
    fails here too.
    """

    def __init__(self, results: Sequence[Sequence[Person2D]] | Mapping[int, Sequence[Person2D]]):
        self._results = results
        self.calls = 0

    def detect(self, frame_rgb: np.ndarray) -> list[Person2D]:
        self._require_open()
        check_frame(frame_rgb)
        index = self.calls
        self.calls += 1
        if isinstance(self._results, Mapping):
            return list(self._results.get(index, []))
        return list(self._results[index]) if index < len(self._results) else []
