"""The demo synthesiser: a small clip, its ground truth, and a real detector's view of it."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from anonymizer.body.anny_model import AnnyBody
from anonymizer.demo.synth import (
    CAMERA_HEIGHT_M,
    CAMERA_PITCH_DEG,
    GroundTruth,
    SynthSpec,
    synthesize_clip,
    synthesize_truth,
)
from anonymizer.render.video import probe_video, read_video_frames

SMALL = dict(width=320, height=240, fps=25.0, seconds=0.4)  # 10 frames


@pytest.fixture(scope="module")
def wave_clip(tmp_path_factory):
    folder = tmp_path_factory.mktemp("synth")
    spec = SynthSpec(action="wave", **SMALL)
    truth = synthesize_clip(spec, folder / "wave.mp4", folder / "wave.json")
    return spec, truth, folder / "wave.mp4", folder / "wave.json"


def test_video_matches_the_spec(wave_clip):
    spec, truth, video, _ = wave_clip
    info = probe_video(video)
    assert (info.width, info.height, info.fps) == (320, 240, 25.0)
    assert info.n_frames == spec.n_frames == 10 == len(truth.frames)
    assert info.codec == "h264" and info.n_audio_streams == 0
    assert not list(video.parent.glob("*.partial"))


def test_truth_file_round_trips(wave_clip):
    _, truth, _, truth_path = wave_clip
    assert GroundTruth.model_validate_json(truth_path.read_text(encoding="utf-8")) == truth
    assert [f.frame for f in truth.frames] == list(range(10))


def test_shape_matches_the_spec(wave_clip):
    spec, truth, _, _ = wave_clip
    assert abs(truth.age_years - spec.age_years) < 0.5
    assert truth.phenotype[0] == spec.gender
    body = AnnyBody()
    height = float(body.height(torch.tensor([truth.phenotype]))[0])
    assert abs(truth.height_m - height) < 1e-6
    assert 1.0 < truth.height_m < 1.35  # a six-year-old


def test_truth_reprojects_and_is_reproduced_by_the_body_model(wave_clip):
    _, truth, _, _ = wave_clip
    cam = truth.camera
    body = AnnyBody()
    frames = truth.frames
    out = body.pose(
        torch.tensor([truth.phenotype]),
        torch.tensor([f.global_orient for f in frames]),
        torch.tensor([f.transl for f in frames]),
        torch.tensor([f.body_pose for f in frames]).reshape(len(frames), -1, 3),
    ).keypoints
    joints = np.array([f.joints3d for f in frames])  # (N, 23, 3)
    assert np.abs(out.numpy() - joints).max() < 2e-3
    uv = np.array([f.keypoints2d for f in frames])
    projected = joints[..., :2] / joints[..., 2:] * (cam.fx, cam.fy) + (cam.cx, cam.cy)
    assert np.allclose(uv, projected, atol=1e-6)
    assert (uv[..., 0] > 0).all() and (uv[..., 0] < cam.width).all()
    assert (uv[..., 1] > 0).all() and (uv[..., 1] < cam.height).all()


def test_waving_hand_is_raised_and_moves(wave_clip):
    _, truth, _, _ = wave_clip
    uv = np.array([f.keypoints2d for f in truth.frames])
    nose_v, right_wrist = uv[:, 0, 1], uv[:, 10]
    assert (right_wrist[:, 1] < nose_v).all()
    assert np.ptp(right_wrist[:, 0]) > 5  # px, side to side


def heights_above_floor(joints: np.ndarray) -> np.ndarray:
    """(..., 3) camera-frame points -> height above the floor, metres."""
    pitch = np.radians(CAMERA_PITCH_DEG)
    up_in_camera = np.array([0.0, -np.cos(pitch), -np.sin(pitch)])
    return CAMERA_HEIGHT_M + joints @ up_in_camera


def test_walk_crosses_the_image_with_feet_on_the_floor():
    truth = synthesize_truth(SynthSpec(action="walk", width=320, height=240))  # 4 s, posed only
    cam = truth.camera
    uv = np.array([f.keypoints2d for f in truth.frames])  # (100, 23, 2)
    assert len(truth.frames) == 100
    assert (uv[..., 0] > 0).all() and (uv[..., 0] < cam.width).all()
    assert (uv[..., 1] > 0).all() and (uv[..., 1] < cam.height).all()
    hips = uv[:, 11:13].mean(1)
    assert hips[-1, 0] - hips[0, 0] > 0.4 * cam.width
    joints = np.array([f.joints3d for f in truth.frames])
    feet = heights_above_floor(joints[:, 15:23])  # ankles, toes, heels
    assert (feet.min(1) < 0.05).all() and (feet.min(1) > -0.01).all()
    # Legs alternate: each ankle is sometimes ahead of the other along the walking direction.
    ahead = joints[:, 15, 0] - joints[:, 16, 0]
    assert ahead.max() > 0.1 and ahead.min() < -0.1


def test_synthesis_is_deterministic(tmp_path):
    spec = SynthSpec(action="walk", width=64, height=48, seconds=0.12)
    first = synthesize_clip(spec, tmp_path / "a.mp4", tmp_path / "a.json")
    second = synthesize_clip(spec, tmp_path / "b.mp4", tmp_path / "b.json")
    assert first == second
    assert (tmp_path / "a.mp4").read_bytes() == (tmp_path / "b.mp4").read_bytes()


def test_mediapipe_finds_the_child(wave_clip):
    mp = pytest.importorskip("mediapipe")
    spec, truth, video, _ = wave_clip
    middle = spec.n_frames // 2
    image = next(frame for index, frame in enumerate(read_video_frames(video)) if index == middle)
    with mp.solutions.pose.Pose(static_image_mode=True, model_complexity=1) as pose:
        result = pose.process(np.ascontiguousarray(image))
    assert result.pose_landmarks is not None
    landmarks = result.pose_landmarks.landmark
    gt = np.array(truth.frames[middle].keypoints2d)
    # BlazePose shoulders and hips (11, 12, 23, 24) against ours (5, 6, 11, 12).
    for blaze, ours in ((11, 5), (12, 6), (23, 11), (24, 12)):
        found = np.array([landmarks[blaze].x * spec.width, landmarks[blaze].y * spec.height])
        assert np.linalg.norm(found - gt[ours]) < 0.05 * spec.height
