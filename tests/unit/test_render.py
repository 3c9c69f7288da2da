"""Offscreen mesh rendering (intrinsics, axes, background) and the H.264 writer."""

from __future__ import annotations

import numpy as np
import pytest

from anonymizer.core.records import Camera
from anonymizer.render.config import RenderConfig
from anonymizer.render.offscreen import (
    MeshRenderer,
    RenderBackendError,
    SceneRenderer,
    SurfaceMesh,
    select_backend,
    vertex_normals,
)
from anonymizer.render.video import H264Writer, VideoError, probe_video, read_video_frames

CAMERA = Camera(fx=200.0, fy=210.0, cx=79.5, cy=59.5, width=160, height=120)
BACKGROUND = (0.10, 0.50, 0.90)
SQUARE_FACES = np.array([[0, 2, 1], [0, 3, 2]])  # counter-clockwise seen from the camera


def square_at(u: float, v: float, half_px: float, depth: float = 2.0) -> np.ndarray:
    """(4, 3) corners of a camera-facing square whose centre projects to pixel (u, v)."""
    corners = [(u - half_px, v - half_px), (u + half_px, v - half_px), (u + half_px, v + half_px), (u - half_px, v + half_px)]
    return np.array([((cu - CAMERA.cx) * depth / CAMERA.fx, (cv - CAMERA.cy) * depth / CAMERA.fy, depth) for cu, cv in corners])


def square_offsets(half_m: float = 0.02) -> np.ndarray:
    return np.array([[-half_m, -half_m, 0.0], [half_m, -half_m, 0.0], [half_m, half_m, 0.0], [-half_m, half_m, 0.0]])


@pytest.fixture(scope="module")
def renderer():
    with MeshRenderer(CAMERA, RenderConfig(background_rgb=BACKGROUND)) as mesh_renderer:
        yield mesh_renderer


def drawn_mask(image: np.ndarray, renderer: MeshRenderer) -> np.ndarray:
    return (image != renderer.background_rgb8).any(-1)


@pytest.mark.parametrize("u, v", [(40.0, 30.0), (120.0, 90.0), (79.5, 59.5), (20.0, 100.0)])
def test_square_lands_on_its_projection(renderer, u, v):
    image = renderer.render([(square_at(u, v, half_px=6.3), SQUARE_FACES, (0.2, 0.3, 0.8))])
    assert image.shape == (CAMERA.height, CAMERA.width, 3) and image.dtype == np.uint8
    rows, cols = np.nonzero(drawn_mask(image, renderer))
    # OSMesa samples pixel centres exactly; Mesa's software EGL with 4x MSAA puts its samples
    # off centre and draws edges up to ~0.4 px away.
    assert abs(cols.mean() - u) < 0.6 and abs(rows.mean() - v) < 0.6
    assert 12 <= cols.max() - cols.min() + 1 <= 14 and 12 <= rows.max() - rows.min() + 1 <= 14


def test_axes_follow_opencv(renderer):
    # A point at +x, +y (camera frame) is drawn right of and below the image centre.
    corner = np.array([0.3, 0.2, 2.0])
    image = renderer.render([(corner + square_offsets(), SQUARE_FACES, (0.9, 0.1, 0.1))])
    rows, cols = np.nonzero(drawn_mask(image, renderer))
    assert cols.min() > CAMERA.cx and rows.min() > CAMERA.cy
    expected_u = CAMERA.fx * corner[0] / corner[2] + CAMERA.cx
    expected_v = CAMERA.fy * corner[1] / corner[2] + CAMERA.cy
    assert abs(cols.mean() - expected_u) < 0.6 and abs(rows.mean() - expected_v) < 0.6


def test_background_is_exactly_the_configured_colour(renderer):
    image = renderer.render([(square_at(80, 60, 20.0), SQUARE_FACES, (0.8, 0.8, 0.2))])
    expected = np.round(np.array(BACKGROUND) * 255).astype(np.uint8)
    assert (renderer.background_rgb8 == expected).all()
    background = ~drawn_mask(image, renderer)
    assert background.sum() > 0.5 * background.size
    assert (image[background] == expected).all()
    assert (image[:5, :5] == expected).all()  # a corner far from the square


def test_empty_scene_is_constant(renderer):
    image = renderer.render([])
    assert (image == renderer.background_rgb8).all()


def test_lit_colour_matches_palette_colour(renderer):
    rgb = (0.45, 0.58, 0.78)
    image = renderer.render([(square_at(80, 60, 30.0), SQUARE_FACES, rgb)])
    centre = image[55:65, 75:85].reshape(-1, 3).astype(float).mean(0)
    assert np.abs(centre - np.array(rgb) * 255).max() < 20


def test_back_faces_are_not_drawn(renderer):
    image = renderer.render([(square_at(80, 60, 20.0), SQUARE_FACES[:, ::-1], (0.2, 0.3, 0.8))])
    assert not drawn_mask(image, renderer).any()


def test_scene_renderer_draws_textures_and_depth():
    with SceneRenderer(CAMERA, background_rgb=(0.0, 0.0, 0.0), ambient=1.0) as scene:
        texture = np.zeros((8, 8, 3), dtype=np.uint8)
        texture[:, 4:] = 255  # right half white
        uv = np.array([[0.0, 1.0], [1.0, 1.0], [1.0, 0.0], [0.0, 0.0]])
        scene.add_static(SurfaceMesh(square_at(80, 60, 40.0, depth=3.0), SQUARE_FACES, uv=uv, texture=texture))
        frame = scene.render([])
    assert frame.color[60, 50].max() < 30 and frame.color[60, 110].min() > 225
    assert abs(float(frame.depth[60, 80]) - 3.0) < 1e-3 and frame.depth[2, 2] == 0


def test_select_backend_refuses_a_switch(renderer):
    loaded = renderer.backend
    assert select_backend("auto") == loaded
    other = "osmesa" if loaded == "egl" else "egl"
    with pytest.raises(RenderBackendError, match="already running"):
        select_backend(other)


def test_vertex_normals_of_a_square_face_the_camera():
    normals = vertex_normals(square_at(80, 60, 10.0) * np.array([1, -1, -1]), SQUARE_FACES)
    assert np.allclose(normals, [0.0, 0.0, 1.0], atol=1e-6)


def test_surface_mesh_needs_one_colouring():
    with pytest.raises(ValueError):
        SurfaceMesh(square_at(80, 60, 1.0), SQUARE_FACES)


def gradient_frames(width: int, height: int, n: int) -> list[np.ndarray]:
    rows, cols = np.mgrid[0:height, 0:width]
    return [
        np.stack([(cols * 2 + 9 * i) % 256, (rows * 2) % 256, np.full_like(rows, 40 + 10 * i)], -1).astype(np.uint8)
        for i in range(n)
    ]


def test_writer_round_trip_is_plain_h264(tmp_path):
    frames = gradient_frames(64, 48, 10)
    path = tmp_path / "clip.mp4"
    with H264Writer(path, 64, 48, 25.0) as writer:
        for frame in frames:
            writer.write(frame)
    assert writer.frames_written == 10 and writer.sha256 is not None
    decoded = list(read_video_frames(path))
    assert len(decoded) == 10
    for original, back in zip(frames, decoded):
        assert back.shape == (48, 64, 3)
        assert np.abs(back.astype(int) - original.astype(int)).mean() < 4
    info = probe_video(path)
    assert info.codec == "h264" and info.pix_fmt == "yuv420p"
    assert (info.width, info.height, info.n_frames, info.fps) == (64, 48, 10, 25.0)
    assert info.n_audio_streams == 0 and info.n_other_streams == 0
    tags = {**info.container_tags, **info.stream_tags}
    assert "creation_time" not in tags and "encoder" not in tags
    data = path.read_bytes()
    assert b"x264" not in data and b"Lavf" not in data and b"Lavc" not in data


def test_writer_is_deterministic(tmp_path):
    frames = gradient_frames(66, 50, 8)
    digests = []
    for attempt in range(3):
        with H264Writer(tmp_path / f"clip{attempt}.mp4", 66, 50, 30.0) as writer:
            for frame in frames:
                writer.write(frame)
        digests.append(writer.sha256)
    assert len(set(digests)) == 1


def test_writer_pads_odd_sizes(tmp_path):
    frames = gradient_frames(33, 21, 3)
    path = tmp_path / "odd.mp4"
    with H264Writer(path, 33, 21, 12.5) as writer:
        for frame in frames:
            writer.write(frame)
    decoded = list(read_video_frames(path))
    assert len(decoded) == 3 and decoded[0].shape == (22, 34, 3)
    assert np.abs(decoded[0][:21, :33].astype(int) - frames[0].astype(int)).mean() < 4
    assert probe_video(path).fps == 12.5


def test_writer_rejects_a_wrong_frame(tmp_path):
    with H264Writer(tmp_path / "bad.mp4", 32, 32, 25) as writer:
        with pytest.raises(VideoError, match="frame 0"):
            writer.write(np.zeros((32, 30, 3), dtype=np.uint8))
