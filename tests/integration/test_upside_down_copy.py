"""An upside-down copy of a real detection track is rejected, and the child under it stays whole.

The demo's anny child waves in front of the camera (1 s at 10 fps, 480 x 360), detected by the
default MediaPipe detector. Each frame gets a second detection: the child's own detected
keypoints flipped top to bottom within their box and moved a little sideways (the kneeling
boy's pose "with its legs in the air", drawn over him). Scored as ``benchmarks/tracking.py``
scores a clip: the copy is no track, nothing is invented, the child is found in every frame.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

from anonymizer.core.records import FrameDetections, Person2D
from anonymizer.detect.registry import create_detector
from anonymizer.keypoints.config import KeypointsConfig
from anonymizer.track.clip import track_clip, tracked_frames
from anonymizer.track.config import TrackConfig
from anonymizer.track.evaluation import score_clip
from anonymizer.track.support import RejectReason

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "unit"))
from track_scenes import Truth  # noqa: E402

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def waving():
    from anonymizer.demo.synth import SynthSpec, iter_frames

    spec = SynthSpec(action="wave", seconds=1.0, fps=10, width=480, height=360, seed=2)
    images, truth = [], []
    for image, frame in iter_frames(spec):
        images.append(image)
        points = np.array(frame.keypoints2d)
        pad = 0.05 * np.ptp(points[:, 1])
        truth.append([Truth(0, points, (*(points.min(0) - pad), *(points.max(0) + pad)))])
    with create_detector(KeypointsConfig()) as detector:
        detections = [FrameDetections(frame=i, persons=detector.detect(image)) for i, image in enumerate(images)]
    return detections, truth


def _flipped_copy(person: Person2D, shift_px: float) -> Person2D:
    points = np.array(person.keypoints, dtype=np.float64)
    x0, y0, x1, y1 = person.box
    points[:, 1] = y0 + y1 - points[:, 1]
    points[:, 0] += shift_px
    return Person2D(box=(x0 + shift_px, y0, x1 + shift_px, y1), score=person.score, keypoints=[tuple(map(float, p)) for p in points])


@pytest.mark.parametrize("shift", [0.05, 0.15])
def test_a_flipped_copy_of_a_real_track_is_rejected(waving, shift):
    detections, truth = waving
    assert all(len(f.persons) == 1 for f in detections)  # the child alone, every frame
    plain = score_clip(truth, list(tracked_frames(detections, track_clip(detections, TrackConfig()), include_flagged=True)))
    doubled = []
    for frame in detections:
        (child,) = frame.persons
        width = child.box[2] - child.box[0]
        doubled.append(FrameDetections(frame=frame.frame, persons=[child, _flipped_copy(child, shift * width)]))
    result = track_clip(doubled, TrackConfig())
    tracks = result.summary.tracks
    assert [t.rejected for t in tracks if t.rejected is not None] == [RejectReason.UPSIDE_DOWN_COPY]
    (child,) = [t for t in tracks if t.rejected is None]
    scores = score_clip(truth, list(tracked_frames(doubled, result, include_flagged=True)))
    assert scores.false_tracks == 0 and scores.double_frames == 0 and scores.tracks == 1
    assert scores.found_share == plain.found_share == {0: 1.0}
    # The copy keeps none of the child's frames from the fit: as many good frames as alone.
    alone = track_clip(detections, TrackConfig()).summary.tracks[0]
    assert child.good_frames == alone.good_frames == len(detections)
