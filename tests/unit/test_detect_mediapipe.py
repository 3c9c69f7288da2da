"""MediaPipe Tasks PoseLandmarker: the bundle built from the wheel, and people in rendered frames."""

from __future__ import annotations

import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest

from anonymizer.detect.config import MediaPipeConfig
from anonymizer.detect.mediapipe_tasks import (
    DETECTOR_ENTRY,
    LANDMARKS_ENTRY,
    WHEEL_MODELS,
    MediaPipePoseDetector,
    cache_root,
    ensure_pose_bundle,
    follow_region,
    tile_regions,
)
from anonymizer.detect.similarity import oks


def test_importing_the_detectors_loads_no_model_library():
    code = (
        "import sys, anonymizer.detect.registry, anonymizer.detect.mediapipe_tasks, anonymizer.detect.onnx_topdown, "
        "anonymizer.keypoints.stage, anonymizer.track.stage; "
        "print(sorted(m for m in ('mediapipe', 'onnxruntime', 'supervision') if m in sys.modules))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


def test_bundle_is_built_once_into_the_cache(tmp_path):
    path = ensure_pose_bundle()
    assert path.parent == cache_root() / "mediapipe"  # $ANONYMIZER_CACHE_DIR, a temporary folder in tests
    with zipfile.ZipFile(path) as bundle:
        assert sorted(bundle.namelist()) == sorted([DETECTOR_ENTRY, LANDMARKS_ENTRY])
        for entry in bundle.infolist():
            assert entry.compress_type == zipfile.ZIP_STORED
    stamp = path.stat().st_mtime_ns
    assert ensure_pose_bundle() == path and path.stat().st_mtime_ns == stamp
    path.write_bytes(b"truncated")  # a damaged bundle is rebuilt
    assert ensure_pose_bundle() == path and zipfile.is_zipfile(path)


def test_the_metadata_is_what_makes_the_bundle_load(tmp_path):
    """A zip of the wheel's two models as they are does not load; the built bundle does."""
    import mediapipe
    from mediapipe.tasks.python import BaseOptions, vision
    from mediapipe.tasks.python.metadata.metadata_writers import model_asset_bundle_utils

    wheel = Path(mediapipe.__file__).parent
    plain = tmp_path / "plain.task"
    model_asset_bundle_utils.create_model_asset_bundle({entry: (wheel / rel).read_bytes() for entry, (rel, _, _) in WHEEL_MODELS.items()}, str(plain))

    def load(path):
        options = vision.PoseLandmarkerOptions(base_options=BaseOptions(model_asset_path=str(path)), running_mode=vision.RunningMode.IMAGE)
        return vision.PoseLandmarker.create_from_options(options)

    with pytest.raises(Exception, match="NormalizationOptions"):
        load(plain)
    load(ensure_pose_bundle(tmp_path / "cache")).close()


def test_tiles_and_follow_crops_cover_what_they_should():
    tiles = tile_regions(640, 480, 2, 0.5)
    assert tiles == [(0, 0, 427, 320), (213, 0, 640, 320), (0, 160, 427, 480), (213, 160, 640, 480)]
    assert tile_regions(640, 480, 1, 0.5) == []
    # Anyone under half a tile lies whole in some tile.
    rng = np.random.default_rng(0)
    for _ in range(200):
        w, h = rng.uniform(10, 213), rng.uniform(10, 160)
        x, y = rng.uniform(0, 640 - w), rng.uniform(0, 480 - h)
        assert any(t[0] <= x and x + w <= t[2] and t[1] <= y and y + h <= t[3] for t in tiles)
    x0, y0, x1, y1 = follow_region((600, 300, 640, 470), 640, 480, 1.6)
    assert x1 - x0 == y1 - y0 == 272 and x1 == 640 and y1 == 480


@pytest.fixture(scope="module")
def detector():
    with MediaPipePoseDetector(MediaPipeConfig()) as mediapipe_detector:
        yield mediapipe_detector


def test_nobody_in_blank_or_noise(detector):
    detector.reset()
    assert detector.detect(np.full((480, 640, 3), 128, np.uint8)) == []
    assert detector.detect(np.random.default_rng(0).integers(0, 256, (480, 640, 3), dtype=np.uint8)) == []


def _matches(people, frame, min_oks=0.5):
    """For each true person of ``frame``: the best OKS of any detection."""
    truth = np.array([np.column_stack([p.keypoints_px, np.ones(23)]) for p in frame.people])
    area = np.array([(p.box[2] - p.box[0]) * (p.box[3] - p.box[1]) for p in frame.people])
    found = np.array([p.keypoints for p in people]).reshape(-1, 23, 3)
    return oks(truth, found, area).max(1) if len(found) else np.zeros(len(truth))


def test_finds_every_person_of_a_rendered_group(detector):
    """Two children and an adult, 3.5-5.5 m away: the whole frame alone misses some, the tiles do not."""
    from anonymizer.demo.scene import SceneSynth, Walker

    walkers = [
        Walker(age_years=5.0, start=(-1.3, 3.6), yaw_deg=20, seed=1),
        Walker(age_years=9.0, start=(0.1, 4.6), yaw_deg=-15, seed=2),
        Walker(age_years=35.0, start=(1.5, 5.4), yaw_deg=-30, gender=0.2, seed=3),
    ]
    with SceneSynth(walkers) as synth:
        (frame,) = synth.frames(1)
    assert all(p.visible_fraction > 0.9 for p in frame.people)
    detector.reset()
    people = detector.detect(frame.image)
    best = _matches(people, frame)
    assert (best > 0.5).all(), best.round(2)
    assert len(people) == 3
    whole_frame_only = MediaPipePoseDetector(MediaPipeConfig(tile_grid=1, follow_previous=False))
    try:
        assert (_matches(whole_frame_only.detect(frame.image), frame) > 0.5).sum() < 3
    finally:
        whole_frame_only.close()
    for person in people:
        x0, y0, x1, y1 = person.box
        assert 0 <= x0 < x1 <= 640 and 0 <= y0 < y1 <= 480


def test_a_left_right_swapped_repeat_of_a_person_is_a_duplicate(detector):
    """A later pass can report a painted-out person again with left and right swapped."""
    from anonymizer.core.records import KEYPOINT_NAMES
    from anonymizer.detect.mediapipe_tasks import _Candidate
    from anonymizer.detect.similarity import mirrored

    rng = np.random.default_rng(0)
    xy = np.column_stack([rng.uniform(100, 200, 23), rng.uniform(50, 400, 23)])
    left = [i for i, n in enumerate(KEYPOINT_NAMES) if n.startswith("left_")]
    xy[left, 0] += 40  # a person facing the camera: their left side at larger x
    points = np.column_stack([xy, np.full(23, 0.9)])
    box = (90.0, 40.0, 250.0, 410.0)
    kept = [_Candidate(points, box, 0.95, False)]
    swapped = _Candidate(mirrored(points), box, 0.8, False)
    assert oks(points[None], swapped.points[None], np.array([160.0 * 370.0]))[0, 0] < 0.5
    assert detector._duplicate(swapped, kept) and kept[0].score == 0.95
    elsewhere = _Candidate(points + [300.0, 0.0, 0.0], (390.0, 40.0, 550.0, 410.0), 0.9, False)
    assert not detector._duplicate(elsewhere, kept)


def test_one_person_standing_is_reported_once(detector):
    """An adult standing alone, followed over frames: one detection a frame, never a mirrored repeat."""
    from anonymizer.demo.scene import SceneSynth, Walker

    with SceneSynth([Walker(age_years=30.0, start=(0.0, 3.5), velocity=(0.0, 0.0), yaw_deg=0, seed=4)], 640, 480) as synth:
        frames = synth.frames(7)
        detector.reset()
        counts = [len(detector.detect(frame.image)) for frame in frames]
    assert counts == [1] * 7, counts
