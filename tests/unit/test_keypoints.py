"""Keypoints: the BlazePose mapping, the landmark conversion, and the detector on rendered bodies."""

from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import pytest

from anonymizer.core.records import KEYPOINT_NAMES, NUM_KEYPOINTS, Person2D
from anonymizer.detect.blazepose import (
    BLAZEPOSE33_TO_KEYPOINTS,
    BOX_PADDING,
    BlazePoseDetector,
    landmarks_to_person,
)
from anonymizer.keypoints.config import KeypointsConfig

WIDTH, HEIGHT = 640, 480
FOCAL_PX = 500.0
BODY_JOINTS = [
    KEYPOINT_NAMES.index(f"{side}_{joint}")
    for joint in ("shoulder", "elbow", "wrist", "hip", "knee", "ankle")
    for side in ("left", "right")
]


def test_mapping_table():
    assert len(BLAZEPOSE33_TO_KEYPOINTS) == NUM_KEYPOINTS == 23
    expected = {
        "nose": 0, "left_eye": 2, "right_eye": 5, "left_ear": 7, "right_ear": 8,
        "left_shoulder": 11, "right_shoulder": 12, "left_elbow": 13, "right_elbow": 14,
        "left_wrist": 15, "right_wrist": 16, "left_hip": 23, "right_hip": 24,
        "left_knee": 25, "right_knee": 26, "left_ankle": 27, "right_ankle": 28,
        "left_big_toe": 31, "right_big_toe": 32, "left_small_toe": None, "right_small_toe": None,
        "left_heel": 29, "right_heel": 30,
    }  # fmt: skip
    assert dict(zip(KEYPOINT_NAMES, BLAZEPOSE33_TO_KEYPOINTS)) == expected
    used = [i for i in BLAZEPOSE33_TO_KEYPOINTS if i is not None]
    assert len(set(used)) == len(used) and all(0 <= i < 33 for i in used)


def _landmarks(visibility: float = 0.9) -> np.ndarray:
    """(33, 3) landmarks on a diagonal, landmark i at (i / 40, i / 40)."""
    rng = np.arange(33) / 40
    return np.stack([rng, rng, np.full(33, visibility)], axis=1)


def test_landmarks_to_person_pixels_confidence_and_score():
    landmarks = _landmarks()
    landmarks[15, 2] = 1.7  # visibility is a logit-derived score that can leave [0, 1]
    landmarks[16, 2] = 0.2
    person = landmarks_to_person(landmarks, WIDTH, HEIGHT, min_keypoint_confidence=0.3)
    assert isinstance(person, Person2D)
    points = np.array(person.keypoints)  # (23, 3)
    assert points[0].tolist() == [0.0, 0.0, 0.9]
    left_hip = KEYPOINT_NAMES.index("left_hip")
    np.testing.assert_allclose(points[left_hip], [23 / 40 * WIDTH, 23 / 40 * HEIGHT, 0.9])
    assert points[KEYPOINT_NAMES.index("left_wrist"), 2] == 1.0
    assert points[KEYPOINT_NAMES.index("right_wrist"), 2] == 0.0
    for side in ("left", "right"):
        small, big = KEYPOINT_NAMES.index(f"{side}_small_toe"), KEYPOINT_NAMES.index(f"{side}_big_toe")
        assert points[small, 2] == 0.0 and points[small, :2].tolist() == points[big, :2].tolist()
    assert person.score == pytest.approx(points[:17, 2].mean())


def test_landmarks_to_person_box_is_padded_and_clipped():
    landmarks = _landmarks()
    landmarks[:, :2] = 0.5
    landmarks[11, :2] = (0.4, 0.3)  # left shoulder
    landmarks[28, :2] = (0.6, 0.7)  # right ankle
    landmarks[0, 2] = 0.1  # not confident: far away but outside the box
    landmarks[0, :2] = (0.0, 0.0)
    box = landmarks_to_person(landmarks, WIDTH, HEIGHT).box
    w, h = 0.2 * WIDTH, 0.4 * HEIGHT
    np.testing.assert_allclose(
        box,
        [0.4 * WIDTH - BOX_PADDING * w, 0.3 * HEIGHT - BOX_PADDING * h,
         0.6 * WIDTH + BOX_PADDING * w, 0.7 * HEIGHT + BOX_PADDING * h],
    )  # fmt: skip
    landmarks[28, :2] = (1.3, 1.2)  # predicted beyond the frame
    x0, y0, x1, y1 = landmarks_to_person(landmarks, WIDTH, HEIGHT).box
    assert (x1, y1) == (WIDTH, HEIGHT) and x0 >= 0 and y0 >= 0


def test_importing_does_not_load_mediapipe():
    code = "import sys, anonymizer.detect.blazepose; print('mediapipe' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


def test_config_is_frozen_and_strict():
    with pytest.raises(ValueError):
        KeypointsConfig(model_complexity=2)
    with pytest.raises(ValueError):
        KeypointsConfig(min_keypoint_confidence=1.5)
    with pytest.raises(ValueError):
        KeypointsConfig(threshold=0.1)


@pytest.fixture(scope="module")
def detector():
    with BlazePoseDetector() as blazepose:
        yield blazepose


def test_nobody_in_blank_or_noise(detector):
    blank = np.full((HEIGHT, WIDTH, 3), 128, np.uint8)
    noise = np.random.default_rng(0).integers(0, 256, (HEIGHT, WIDTH, 3), dtype=np.uint8)
    assert detector.detect(blank) == []
    assert detector.detect(noise) == []


def test_detector_rejects_bad_frames_and_closes():
    with BlazePoseDetector() as blazepose:
        with pytest.raises(ValueError):
            blazepose.detect(np.zeros((HEIGHT, WIDTH), np.uint8))
    with pytest.raises(RuntimeError):
        blazepose.detect(np.zeros((HEIGHT, WIDTH, 3), np.uint8))
    blazepose.close()


def render_anny_child() -> tuple[np.ndarray, np.ndarray]:
    """A 6-year-old anny body standing 3 m in front of the camera, arms slightly out.

    Returns:
        frame: (480, 640, 3) uint8 RGB, skin-coloured mesh over grey.
        keypoints_px: (23, 2) anny's keypoints projected into the frame, pixels.
    """
    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
    import pyrender
    import torch
    import trimesh

    from anonymizer.body.anny_model import AnnyBody

    body = AnnyBody()
    phenotype = torch.tensor([[0.5, 0.27, 0.5, 0.5, 0.5, 0.5]])  # age 0.27: about 6 years
    with torch.no_grad():
        out = body.pose(
            phenotype,
            body.camera_facing_orient(1),
            torch.tensor([[0.0, 0.0, 3.0]]),
            torch.zeros(1, len(body.pose_bones), 3),
            vertices=True,
        )
    verts = out.vertices[0].double().numpy()  # (V, 3) metres, OpenCV camera frame
    keypoints = out.keypoints[0].double().numpy()  # (23, 3) metres, OpenCV camera frame
    # Centre the body vertically in the frame.
    middle = np.array([0.0, (verts[:, 1].max() + verts[:, 1].min()) / 2, 0.0])
    verts, keypoints = verts - middle, keypoints - middle

    opengl_verts = verts * np.array([1.0, -1.0, -1.0])  # OpenGL camera: y up, looking along -z
    mesh = trimesh.Trimesh(opengl_verts, body.faces.numpy(), process=False)
    skin = pyrender.MetallicRoughnessMaterial(
        baseColorFactor=(0.87, 0.68, 0.58, 1.0), metallicFactor=0.0, roughnessFactor=0.8
    )
    scene = pyrender.Scene(bg_color=(0.5, 0.5, 0.5, 1.0), ambient_light=(0.35, 0.35, 0.35))
    scene.add(pyrender.Mesh.from_trimesh(mesh, material=skin, smooth=True))
    camera = pyrender.IntrinsicsCamera(FOCAL_PX, FOCAL_PX, WIDTH / 2, HEIGHT / 2, znear=0.1, zfar=20.0)
    scene.add(camera, pose=np.eye(4))
    scene.add(pyrender.DirectionalLight(color=(1.0, 1.0, 1.0), intensity=3.0), pose=np.eye(4))
    renderer = pyrender.OffscreenRenderer(WIDTH, HEIGHT)
    try:
        frame, _ = renderer.render(scene)
    finally:
        renderer.delete()
    keypoints_px = FOCAL_PX * keypoints[:, :2] / keypoints[:, 2:] + np.array([WIDTH / 2, HEIGHT / 2])
    return frame, keypoints_px


def test_detector_finds_a_rendered_child(detector):
    frame, expected_px = render_anny_child()
    persons = detector.detect(frame)
    assert len(persons) == 1
    person = persons[0]
    points = np.array(person.keypoints)  # (23, 3)
    assert person.score > 0.8
    error_px = np.linalg.norm(points[BODY_JOINTS, :2] - expected_px[BODY_JOINTS], axis=1)
    assert error_px.max() < 0.05 * HEIGHT, dict(zip([KEYPOINT_NAMES[k] for k in BODY_JOINTS], error_px.round(1)))
    assert (points[BODY_JOINTS, 2] > 0.5).all()
    x0, y0, x1, y1 = person.box
    assert 0 <= x0 < expected_px[:, 0].min() and expected_px[:, 0].max() < x1 <= WIDTH
    assert 0 <= y0 < expected_px[:, 1].min() and expected_px[:, 1].max() < y1 <= HEIGHT
