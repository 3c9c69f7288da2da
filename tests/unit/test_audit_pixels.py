"""Pixel-leak check: mesh shading over a constant background passes; any source pixel fails."""

from __future__ import annotations

import numpy as np
import pytest

from anonymizer.audit.config import PixelLeakConfig
from anonymizer.audit.pixels import analyse_frame, check_pixel_leak, srgb8_to_linear
from anonymizer.render.config import DEFAULT_PALETTE
from anonymizer.render.video import H264Writer, read_video_frames

BG = np.array([235, 235, 235], dtype=np.uint8)
H, W = 120, 160


def _linear_to_srgb8(x):
    x = np.clip(x, 0, 1)
    return np.round(255 * np.where(x <= 0.0031308, 12.92 * x, 1.055 * x ** (1 / 2.4) - 0.055)).astype(np.uint8)


def _shaded_render(t: int) -> np.ndarray:
    """Two Lambert-shaded ellipsoids (palette colours 0 and 1) over the background."""
    frame = np.tile(BG, (H, W, 1))
    yy, xx = np.mgrid[0:H, 0:W]
    for k, (cx, cy, rx, ry) in enumerate(((50 + t, 60, 18, 40), (110, 55, 14, 30))):
        u, v = (xx - cx) / rx, (yy - cy) / ry
        inside = u**2 + v**2 < 1
        nz = np.sqrt(np.clip(1 - u**2 - v**2, 0, 1))
        light = 0.35 + 0.65 * nz
        albedo = srgb8_to_linear(np.round(np.asarray(DEFAULT_PALETTE[k]) * 255))
        frame[inside] = _linear_to_srgb8(light[inside, None] * albedo)
    return frame


def _source(t: int) -> np.ndarray:
    rng = np.random.default_rng(t)
    room = rng.integers(60, 200, (H // 4, W // 4, 3)).repeat(4, 0).repeat(4, 1).astype(np.uint8)  # a textured wall
    room[40:100, 35:65] = (205, 160, 130)  # a person's skin and clothes
    room[50:70, 40:60] = rng.integers(90, 230, (20, 20, 3))
    return room


def _through_h264(frames, tmp_path):
    path = tmp_path / "v.mp4"
    with H264Writer(path, W, H, 25) as writer:
        for f in frames:
            writer.write(f)
    return list(read_video_frames(path))


@pytest.fixture(scope="module")
def encoded(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("pix")
    renders = [_shaded_render(t) for t in range(4)]
    sources = [_source(t) for t in range(4)]
    blended = [(0.7 * r + 0.3 * s).astype(np.uint8) for r, s in zip(renders, sources)]
    pasted = []
    for r, s in zip(renders, sources):
        p = r.copy()
        p[45:65, 40:60] = s[45:65, 40:60]  # a face-sized patch of the source inside the mesh
        pasted.append(p)
    unmasked = [np.where((np.abs(r.astype(int) - BG).max(-1) <= 2)[..., None], s, r) for r, s in zip(renders, sources)]
    return {
        "clean": _through_h264(renders, tmp),
        "blended": _through_h264(blended, tmp),
        "pasted": _through_h264(pasted, tmp),
        "unmasked": _through_h264(unmasked, tmp),
        "sources": sources,
    }


def _check(frames, sources, config=PixelLeakConfig()):
    return check_pixel_leak(frames, sources, BG, DEFAULT_PALETTE, config)


def test_a_clean_mesh_render_passes(encoded):
    result = _check(encoded["clean"], encoded["sources"])
    assert result.passed, result
    assert result.frames_checked == 4 and result.source_compared
    assert result.worst_unexplained_fraction < 0.005 and result.worst_source_similarity < 0.4


@pytest.mark.parametrize("leak", ["blended", "pasted", "unmasked"])
def test_a_leaking_render_fails(encoded, leak):
    result = _check(encoded[leak], encoded["sources"])
    assert not result.passed
    assert result.failing_frame_count == 4


def test_the_pasted_patch_is_found_as_one_region(encoded):
    stats = analyse_frame(encoded["pasted"][0], BG, DEFAULT_PALETTE, PixelLeakConfig(), encoded["sources"][0])
    clean = analyse_frame(encoded["clean"][0], BG, DEFAULT_PALETTE, PixelLeakConfig(), encoded["sources"][0])
    assert stats.largest_region_px > 150 > 30 > clean.largest_region_px


def test_a_blended_source_is_found_by_similarity_alone(encoded):
    stats = analyse_frame(encoded["blended"][0], BG, DEFAULT_PALETTE, PixelLeakConfig(), encoded["sources"][0])
    assert stats.source_similarity > 0.4


def test_without_the_source_the_check_does_not_pass(encoded):
    result = _check(encoded["clean"], None)
    assert not result.passed and not result.source_compared
    assert any("not compared" in p for p in result.problems)


def test_a_short_or_mismatched_source_does_not_pass(encoded):
    assert not _check(encoded["clean"], encoded["sources"][:2]).passed
    small = [s[:60, :80] for s in encoded["sources"]]
    assert not _check(encoded["clean"], small).passed


def test_a_wrong_background_colour_is_unexplained(encoded):
    shifted = [np.clip(f.astype(int) - 20, 0, 255).astype(np.uint8) for f in encoded["clean"]]
    assert not _check(shifted, encoded["sources"]).passed


def _whole_frame_reference(render, background_rgb8, palette_rgb, config, source):
    """The check as first written: every test on the whole frame, every colour afresh."""
    from scipy import ndimage

    from anonymizer.audit.pixels import _blend_residual, _fine_detail, _luma, _shading_residual

    bg8 = np.asarray(background_rgb8, dtype=np.int16)
    background = np.abs(render.astype(np.int16) - bg8).max(axis=-1) <= config.background_tolerance
    band = ~background & ndimage.binary_dilation(background, iterations=config.edge_band_px)
    interior = ~background & ~band
    palette = srgb8_to_linear(np.round(np.asarray(palette_rgb, dtype=np.float64) * 255.0))
    lin = srgb8_to_linear(render)
    unexplained = np.zeros(background.shape, dtype=bool)
    unexplained[interior] = _shading_residual(lin[interior], palette) > config.shading_tolerance
    unexplained[band] = _blend_residual(lin[band], palette, srgb8_to_linear(bg8.astype(np.float64))) > config.shading_tolerance
    labels, n = ndimage.label(unexplained, structure=np.ones((3, 3)))
    largest = int(np.bincount(labels.ravel())[1:].max()) if n else 0
    a = _fine_detail(_luma(render))
    b = _fine_detail(_luma(source))
    a, b = a - a.mean(), b - b.mean()
    return float(unexplained.mean()), largest, float((a * b).sum() / np.sqrt((a * a).sum() * (b * b).sum()))


@pytest.mark.parametrize("kind", ["clean", "blended", "pasted", "unmasked", "edge"])
def test_windowed_and_remembered_colours_give_the_whole_frame_figures(encoded, kind):
    # One PixelLeakCheck remembers colours across frames and works in a window around the
    # foreground; its figures must be those of testing every pixel of the whole frame afresh.
    frames = list(encoded[kind]) if kind != "edge" else [np.roll(f, (-40, -45), axis=(0, 1)) for f in encoded["clean"]]
    from anonymizer.audit.pixels import PixelLeakCheck

    check = PixelLeakCheck(BG, DEFAULT_PALETTE, PixelLeakConfig())
    for frame, source in zip(frames, encoded["sources"]):
        stats = check.add(frame, source)
        expected = _whole_frame_reference(frame, BG, DEFAULT_PALETTE, PixelLeakConfig(), source)
        assert (stats.unexplained_fraction, stats.largest_region_px, stats.source_similarity) == expected
