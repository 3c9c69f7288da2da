"""Pixel-leak check: a rendered frame may hold only mesh shading over a constant background.

A mesh video is drawn from fitted parameters alone (:mod:`anonymizer.render`), so each of its
pixels is one of three things, and this module tests every pixel for them:

- **background**: the configured constant colour, within the codec's error;
- **mesh shading**: inside a silhouette, a palette colour scaled by the light (linear RGB
  ``s * palette_k``);
- **edge blend**: within a few pixels of a silhouette, a mix of a palette colour and the
  background (anti-aliasing and the codec's chroma subsampling make these).

Anything else (skin, hair, clothing print, a textured wall, a source frame blended in) is
*unexplained*. A frame fails when too many of its pixels are unexplained, or when they form a
patch larger than a few pixels (codec noise at outlines only makes specks). A frame is also compared with its source frame: the correlation of their fine
detail (difference of Gaussians) must stay low, as a render shares at most the person's outline
with its source, while a blended or pasted source shares its texture.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Iterable, Sequence

import numpy as np
from scipy import ndimage

from anonymizer.audit.config import PixelLeakConfig
from anonymizer.audit.records import PixelLeakAudit

logger = logging.getLogger(__name__)

_DARK = 0.02  # linear intensity below which a pixel's colour ratio is noise
_SHADE_MAX = 1.25  # light never makes a surface much brighter than its colour (ambient + head-on)


@dataclass(frozen=True)
class FrameLeak:
    """What one frame holds besides background and mesh shading.

    Attributes:
        unexplained_fraction: share of all pixels that are neither background, mesh shading
            nor an edge blend.
        largest_region_px: pixels of the largest connected patch of unexplained pixels (a
            pasted face or hand makes one; codec noise at outlines makes only specks).
        source_similarity: correlation (-1..1) of the frame's fine detail with its source
            frame's; None without a source frame.
    """

    unexplained_fraction: float
    largest_region_px: int
    source_similarity: float | None


def srgb8_to_linear(rgb8: np.ndarray) -> np.ndarray:
    """(..., 3) uint8 display values -> float64 linear light in [0, 1]."""
    x = np.asarray(rgb8, dtype=np.float64) / 255.0
    return np.where(x <= 0.04045, x / 12.92, ((x + 0.055) / 1.055) ** 2.4)


def _luma(rgb8: np.ndarray) -> np.ndarray:
    """(H, W) BT.709 luma in 8-bit levels."""
    x = np.asarray(rgb8, dtype=np.float64)
    return 0.2126 * x[..., 0] + 0.7152 * x[..., 1] + 0.0722 * x[..., 2]


def _fine_detail(gray: np.ndarray) -> np.ndarray:
    """Difference of Gaussians (sigma 1 and 3 px): edges and texture, no smooth shading."""
    return ndimage.gaussian_filter(gray, 1.0) - ndimage.gaussian_filter(gray, 3.0)


def _shading_residual(x: np.ndarray, palette: np.ndarray) -> np.ndarray:
    """(N,) smallest relative distance of linear pixels (N, 3) from ``s * palette_k``, 0 <= s <= _SHADE_MAX."""
    best = np.full(len(x), np.inf)
    for p in palette:
        s = np.clip(x @ p / (p @ p), 0.0, _SHADE_MAX)
        fit = s[:, None] * p[None]
        rel = np.linalg.norm(x - fit, axis=1) / np.maximum(np.linalg.norm(fit, axis=1), _DARK)
        best = np.minimum(best, rel)
    return best


def _blend_residual(x: np.ndarray, palette: np.ndarray, background: np.ndarray) -> np.ndarray:
    """(N,) smallest relative distance of pixels from ``a * palette_k + b * background``, a, b >= 0."""
    best = _shading_residual(x, np.vstack([palette, background[None]]))
    for p in palette:
        basis = np.stack([p, background], axis=1)  # (3, 2)
        coef, *_ = np.linalg.lstsq(basis, x.T, rcond=None)  # (2, N)
        ok = (coef >= 0).all(axis=0)
        fit = (basis @ coef).T
        rel = np.linalg.norm(x - fit, axis=1) / np.maximum(np.linalg.norm(fit, axis=1), _DARK)
        best = np.where(ok, np.minimum(best, rel), best)
    return best


def analyse_frame(
    render: np.ndarray,
    background_rgb8: Sequence[int],
    palette_rgb: Sequence[Sequence[float]],
    config: PixelLeakConfig,
    source: np.ndarray | None = None,
) -> FrameLeak:
    """Test every pixel of one rendered frame.

    Args:
        render: (H, W, 3) uint8 RGB frame of the mesh video.
        background_rgb8: the render's constant background, 8-bit RGB.
        palette_rgb: mesh colours, display RGB in [0, 1].
        config: tolerances.
        source: (H, W, 3) uint8 RGB source frame at the same index, or None.
    """
    render = np.asarray(render)
    bg8 = np.asarray(background_rgb8, dtype=np.int16)
    diff = np.abs(render.astype(np.int16) - bg8).max(axis=-1)
    background = diff <= config.background_tolerance
    foreground = ~background
    if config.edge_band_px > 0:
        near_bg = ndimage.binary_dilation(background, iterations=config.edge_band_px)
        # A silhouette's outline seen from inside, and the codec's ringing just outside it.
        band = foreground & near_bg
    else:
        band = np.zeros_like(background)
    interior = foreground & ~band

    palette = srgb8_to_linear(np.round(np.asarray(palette_rgb, dtype=np.float64) * 255.0))
    bg_lin = srgb8_to_linear(bg8.astype(np.float64))
    lin = srgb8_to_linear(render)
    unexplained = np.zeros(background.shape, dtype=bool)
    if interior.any():
        unexplained[interior] = _shading_residual(lin[interior], palette) > config.shading_tolerance
    if band.any():
        unexplained[band] = _blend_residual(lin[band], palette, bg_lin) > config.shading_tolerance

    if unexplained.any():
        labels, n = ndimage.label(unexplained, structure=np.ones((3, 3)))
        largest = int(np.bincount(labels.ravel())[1:].max()) if n else 0
    else:
        largest = 0

    similarity = None
    if source is not None:
        detail = _fine_detail(_luma(render))
        other = _fine_detail(_luma(source))
        a = detail - detail.mean()
        b = other - other.mean()
        denom = float(np.sqrt((a * a).sum() * (b * b).sum()))
        similarity = float((a * b).sum() / denom) if denom > 0 else 0.0
    return FrameLeak(float(unexplained.mean()), largest, similarity)


class PixelLeakCheck:
    """Accumulates :func:`analyse_frame` over a video, frame by frame, into a :class:`PixelLeakAudit`.

    A video passes when every frame stays under each limit of ``config`` and every frame was
    compared with its source frame; a missing or short source, or frames of another size, fail
    the check (nothing is assumed).
    """

    def __init__(self, background_rgb8: Sequence[int], palette_rgb: Sequence[Sequence[float]], config: PixelLeakConfig):
        self.background_rgb8 = background_rgb8
        self.palette_rgb = palette_rgb
        self.config = config
        self.frames = 0
        self.compared = 0
        self.failing: list[int] = []
        self.problems: list[str] = []
        self.worst_unexplained = 0.0
        self.worst_region = 0
        self.worst_similarity: float | None = None

    def add(self, render: np.ndarray, source: np.ndarray | None) -> FrameLeak:
        index = self.frames
        if source is not None and source.shape != render.shape:
            self.problems.append(
                f"frame {index}: render {render.shape[1]}x{render.shape[0]} but source {source.shape[1]}x{source.shape[0]}"
            )
            source = None
        stats = analyse_frame(render, self.background_rgb8, self.palette_rgb, self.config, source)
        self.frames += 1
        self.worst_unexplained = max(self.worst_unexplained, stats.unexplained_fraction)
        self.worst_region = max(self.worst_region, stats.largest_region_px)
        if stats.source_similarity is not None:
            self.compared += 1
            self.worst_similarity = (
                stats.source_similarity if self.worst_similarity is None else max(self.worst_similarity, stats.source_similarity)
            )
        if (
            stats.unexplained_fraction > self.config.max_unexplained_fraction
            or stats.largest_region_px > self.config.max_unexplained_region_px
            or (stats.source_similarity is not None and stats.source_similarity > self.config.max_source_similarity)
        ):
            self.failing.append(index)
        return stats

    def result(self) -> PixelLeakAudit:
        compared = self.frames > 0 and self.compared == self.frames
        problems = list(self.problems)
        if not compared:
            problems.append(f"{self.frames - self.compared} of {self.frames} frame(s) not compared with a source frame")
        if self.failing:
            logger.warning("pixel-leak check: %d of %d frame(s) hold more than mesh shading", len(self.failing), self.frames)
        return PixelLeakAudit(
            frames_checked=self.frames,
            source_compared=compared,
            worst_unexplained_fraction=self.worst_unexplained,
            worst_unexplained_region_px=self.worst_region,
            worst_source_similarity=self.worst_similarity,
            failing_frames=self.failing[:50],
            failing_frame_count=len(self.failing),
            problems=problems,
            passed=self.frames > 0 and not self.failing and not problems,
        )


def check_pixel_leak(
    renders: Iterable[np.ndarray],
    sources: Iterable[np.ndarray] | None,
    background_rgb8: Sequence[int],
    palette_rgb: Sequence[Sequence[float]],
    config: PixelLeakConfig,
) -> PixelLeakAudit:
    """Check every frame of a mesh video against the render model and its source's frames."""
    check = PixelLeakCheck(background_rgb8, palette_rgb, config)
    source_iter = iter(sources) if sources is not None else None
    for render in renders:
        check.add(render, next(source_iter, None) if source_iter is not None else None)
    return check.result()
