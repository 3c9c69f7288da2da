"""One conformance test class every detector adapter passes, the registry, and the keypoints stage."""

from __future__ import annotations

import json

import numpy as np
import pytest

from anonymizer.core.errors import ConfigError, InputError
from anonymizer.core.records import ClipInfo, FrameDetections, Person2D, SourceKind
from anonymizer.core.stage import Unit
from anonymizer.detect.base import FakeDetector, PoseDetector
from anonymizer.detect.config import DetectorKind, ImportConfig, OnnxTopDownConfig
from anonymizer.detect.importers import write_anonymizer
from anonymizer.detect.layouts import person_from_points
from anonymizer.detect.registry import create_detector
from anonymizer.ingest.stage import IngestOutput
from anonymizer.keypoints import stage as keypoints_stage
from anonymizer.keypoints.config import KeypointsConfig
from test_detect_onnx import build_detector, build_heatmap_pose, scene

W, H = 640, 480


class DetectorConformance:
    """Subclasses give ``make_detector`` and ``frame_with_people`` (a frame and how many it holds)."""

    def make_detector(self, tmp_path) -> PoseDetector:
        raise NotImplementedError

    def frame_with_people(self) -> tuple[np.ndarray, int]:
        raise NotImplementedError

    def test_is_a_pose_detector_and_finds_the_people(self, tmp_path):
        frame, expected = self.frame_with_people()
        with self.make_detector(tmp_path) as detector:
            assert isinstance(detector, PoseDetector)
            people = detector.detect(frame)
        assert len(people) == expected
        for person in people:
            assert isinstance(person, Person2D) and len(person.keypoints) == 23
            x0, y0, x1, y1 = person.box
            assert 0 <= x0 < x1 <= frame.shape[1] and 0 <= y0 < y1 <= frame.shape[0]

    def test_rejects_frames_that_are_not_rgb_uint8(self, tmp_path):
        with self.make_detector(tmp_path) as detector:
            for bad in (np.zeros((H, W), np.uint8), np.zeros((H, W, 4), np.uint8), np.zeros((H, W, 3), np.float32)):
                with pytest.raises(ValueError, match="uint8 RGB"):
                    detector.detect(bad)

    def test_closed_detector_refuses_and_close_is_idempotent(self, tmp_path):
        detector = self.make_detector(tmp_path)
        detector.close()
        detector.close()
        with pytest.raises(RuntimeError, match="closed"):
            detector.detect(np.zeros((H, W, 3), np.uint8))


class TestFakeDetector(DetectorConformance):
    def make_detector(self, tmp_path):
        frame, _, points = scene()
        return FakeDetector([[person_from_points(np.column_stack([np.resize(points, (23, 2)), np.ones(23)]), W, H)]])

    def frame_with_people(self):
        return scene()[0], 1


class TestOnnxTopDown(DetectorConformance):
    def make_detector(self, tmp_path):
        config = OnnxTopDownConfig(
            detector_model=build_detector(tmp_path / "d.onnx"),
            pose_model=build_heatmap_pose(tmp_path / "p.onnx"),
            detector_bgr=False,
            pose_mean=(0.0, 0.0, 0.0),
            pose_std=(255.0, 255.0, 255.0),
        )
        return create_detector(KeypointsConfig(detector=DetectorKind.ONNX_TOPDOWN, onnx=config))

    def frame_with_people(self):
        return scene()[0], 1


@pytest.mark.parametrize("kind", [DetectorKind.MEDIAPIPE_MULTIPOSE, DetectorKind.MEDIAPIPE_BLAZEPOSE])
def test_mediapipe_detectors_conform(kind):
    """The MediaPipe adapters, on the conformance checks that need no rendered person."""
    detector = create_detector(KeypointsConfig(detector=kind))
    assert isinstance(detector, PoseDetector)
    with detector:
        assert detector.detect(np.full((H, W, 3), 90, np.uint8)) == []
        with pytest.raises(ValueError, match="uint8 RGB"):
            detector.detect(np.zeros((H, W), np.uint8))
    with pytest.raises(RuntimeError, match="closed"):
        detector.detect(np.zeros((H, W, 3), np.uint8))


def test_config_needs_the_onnx_section_and_import_has_no_frame_detector():
    with pytest.raises(ValueError, match=r"\[keypoints.onnx\]"):
        KeypointsConfig(detector="onnx-topdown")
    with pytest.raises(ConfigError, match="reads keypoint files"):
        create_detector(KeypointsConfig(detector="import"))
    assert KeypointsConfig().detector == DetectorKind.MEDIAPIPE_MULTIPOSE
    assert KeypointsConfig(detector="import").import_config == ImportConfig()


def _spec(tmp_path, source, config, n_frames=4):
    from anonymizer.pipeline.config import PipelineConfig

    ingest = tmp_path / "work" / "ingest" / "ingest-key"
    ingest.mkdir(parents=True, exist_ok=True)
    IngestOutput.write(ingest, ClipInfo(clip_id="clip", kind=SourceKind.VIDEO, fps=25.0, width=W, height=H, n_frames=n_frames, duration_s=n_frames / 25))
    return Unit(
        stage="keypoints", key="keypoints-key", clip_id="clip", code_version="test", config=config,
        pipeline=PipelineConfig(keypoints=config), store_root=tmp_path / "work", inputs={"ingest": "ingest-key"}, source=source,
    )


def test_stage_imports_keypoints_beside_the_source(tmp_path):
    source = tmp_path / "session.mp4"
    source.write_bytes(b"never decoded in import mode")
    person = person_from_points(np.column_stack([np.arange(23) * 5.0, np.arange(23) * 4.0, np.full(23, 0.9)]), W, H)
    write_anonymizer(tmp_path / "session.mp4.keypoints.json", [FrameDetections(frame=1, persons=[person])])
    out = tmp_path / "out"
    out.mkdir()
    ticks = []
    summary = keypoints_stage.run(_spec(tmp_path, source, KeypointsConfig(detector="import")), out, ticks.append)
    records = list(keypoints_stage.KeypointsOutput(out).detections())
    assert [r.frame for r in records] == [0, 1, 2, 3] and records[1].persons == [person] and records[0].persons == []
    assert summary["frames"] == 4 and summary["frames_with_person"] == 1 and len(ticks) == 4
    coco = tmp_path / "other.mp4"
    (tmp_path / "other.mp4.coco.json").write_text(json.dumps([{"image_id": 9, "keypoints": [1.0, 1.0, 0.9] * 17, "score": 0.9}]))
    config = KeypointsConfig(detector="import", precomputed=ImportConfig(format="coco", suffix=".coco.json"))
    with pytest.raises(InputError, match=r"frames \[9\] are beyond the clip's 4 frames"):
        keypoints_stage.run(_spec(tmp_path, coco, config), out, ticks.append)
    with pytest.raises(InputError, match="no precomputed keypoints"):
        keypoints_stage.run(_spec(tmp_path, tmp_path / "missing.mp4", KeypointsConfig(detector="import")), out, ticks.append)
