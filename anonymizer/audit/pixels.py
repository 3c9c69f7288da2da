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


# The same conversion tabled for the 256 8-bit levels: a lookup gives exactly the values above.
_SRGB8_TO_LINEAR = srgb8_to_linear(np.arange(256, dtype=np.uint8))


def _luma(rgb8: np.ndarray) -> np.ndarray:
    """(H, W) BT.709 luma in 8-bit levels."""
    x = np.asarray(rgb8, dtype=np.float64)
    return 0.2126 * x[..., 0] + 0.7152 * x[..., 1] + 0.0722 * x[..., 2]


# Difference of Gaussians (sigma 1 and 3 px); scipy's filters reach truncate x sigma pixels.
_DETAIL_SIGMAS = (1.0, 3.0)
_DETAIL_REACH_PX = int(4.0 * max(_DETAIL_SIGMAS) + 0.5)


def _fine_detail(gray: np.ndarray) -> np.ndarray:
    """Difference of Gaussians (sigma 1 and 3 px): edges and texture, no smooth shading."""
    return ndimage.gaussian_filter(gray, _DETAIL_SIGMAS[0]) - ndimage.gaussian_filter(gray, _DETAIL_SIGMAS[1])


def _window(mask: np.ndarray, margin: int) -> tuple[slice, slice] | None:
    """Rows and columns of ``mask``'s bounding box grown by ``margin`` pixels (clipped), or None if empty."""
    rows = np.flatnonzero(mask.any(axis=1))
    if rows.size == 0:
        return None
    cols = np.flatnonzero(mask.any(axis=0))
    height, width = mask.shape
    return (
        slice(max(int(rows[0]) - margin, 0), min(int(rows[-1]) + margin + 1, height)),
        slice(max(int(cols[0]) - margin, 0), min(int(cols[-1]) + margin + 1, width)),
    )


def _render_detail(render: np.ndarray, changed: np.ndarray, background_rgb8: np.ndarray) -> np.ndarray:
    """:func:`_fine_detail` of a render's luma, filtered only where it is not that of the background.

    ``changed``: (H, W) pixels that are not exactly the background colour. A pixel's filtered
    value depends on the pixels within :data:`_DETAIL_REACH_PX`; outside the box of ``changed``
    grown by twice that (so a reflected window border also sees background only) every one of them
    is exactly the background, so the value there is the filtered constant, computed on a small
    constant patch with the same arithmetic. The result equals filtering the whole frame.
    """
    background_luma = _luma(background_rgb8.astype(np.float64)[None, None])[0, 0]
    patch = np.full((2 * _DETAIL_REACH_PX + 1,) * 2, background_luma)
    out = np.full(changed.shape, _fine_detail(patch)[_DETAIL_REACH_PX, _DETAIL_REACH_PX])
    window = _window(changed, 2 * _DETAIL_REACH_PX + 1)
    if window is not None:
        out[window] = _fine_detail(_luma(render[window]))
    return out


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


class ColourVerdicts:
    """Whether each 8-bit colour is explained, remembered across the frames of one video.

    A pixel's verdict depends on its colour alone (and on whether it lies in the edge band, where
    a blend with the background also explains it), and a mesh video holds a few thousand distinct
    colours, so each is tested once per video: :func:`_shading_residual` and
    :func:`_blend_residual` run on the colours not seen before, one row per colour, and give each
    the verdict they give any pixel of that colour. The tables are allocated at first use.
    """

    def __init__(self, palette: np.ndarray, background_linear: np.ndarray, tolerance: float):
        self.palette = palette
        self.background_linear = background_linear
        self.tolerance = tolerance
        self._tables: dict[str, np.ndarray] = {}  # "interior"/"band" -> (2**24,) int8: -1 untested, 0, 1

    def unexplained(self, pixels: np.ndarray, band: bool) -> np.ndarray:
        """(N,) bool for (N, 3) uint8 pixels."""
        kind = "band" if band else "interior"
        table = self._tables.get(kind)
        if table is None:
            table = self._tables[kind] = np.full(1 << 24, -1, dtype=np.int8)
        keys = (pixels[:, 0].astype(np.int32) << 16) | (pixels[:, 1].astype(np.int32) << 8) | pixels[:, 2]
        verdict = table[keys]
        new = np.unique(keys[verdict < 0])
        if new.size:
            rgb = np.stack([(new >> 16) & 255, (new >> 8) & 255, new & 255], axis=1)
            lin = _SRGB8_TO_LINEAR[rgb]
            residual = (
                _blend_residual(lin, self.palette, self.background_linear) if band else _shading_residual(lin, self.palette)
            )
            table[new] = residual > self.tolerance
            verdict = table[keys]
        return verdict.astype(bool)


def _verdicts(background_rgb8: np.ndarray, palette_rgb, config: PixelLeakConfig) -> ColourVerdicts:
    palette = srgb8_to_linear(np.round(np.asarray(palette_rgb, dtype=np.float64) * 255.0))
    return ColourVerdicts(palette, srgb8_to_linear(np.asarray(background_rgb8).astype(np.float64)), config.shading_tolerance)


def analyse_frame(
    render: np.ndarray,
    background_rgb8: Sequence[int],
    palette_rgb: Sequence[Sequence[float]],
    config: PixelLeakConfig,
    source: np.ndarray | None = None,
    verdicts: ColourVerdicts | None = None,
) -> FrameLeak:
    """Test every pixel of one rendered frame.

    Args:
        render: (H, W, 3) uint8 RGB frame of the mesh video.
        background_rgb8: the render's constant background, 8-bit RGB.
        palette_rgb: mesh colours, display RGB in [0, 1].
        config: tolerances.
        source: (H, W, 3) uint8 RGB source frame at the same index, or None.
        verdicts: the colours already tested in this video (:class:`PixelLeakCheck` keeps one);
            None tests this frame's colours afresh. Either way the figures are the same.

    Every pixel is tested; the work on a pixel that is plain background (most of a mesh video) is
    only the comparison that finds it so. The edge band, the colour tests and the render's fine
    detail are computed in a window around the foreground, which gives the same figures as
    computing them over the whole frame (each depends only on pixels a few pixels away, all
    background outside that window).
    """
    render = np.asarray(render)
    bg8 = np.asarray(background_rgb8, dtype=np.int16)
    # The largest channel difference; three slices rather than max(axis=-1), which numpy reduces
    # slowly over an axis of length 3.
    deviation = np.abs(render.astype(np.int16) - bg8)
    diff = np.maximum(np.maximum(deviation[..., 0], deviation[..., 1]), deviation[..., 2])
    background = diff <= config.background_tolerance
    foreground = ~background
    unexplained = np.zeros(background.shape, dtype=bool)
    # Dilation by ``edge_band_px`` reaches that many pixels; one more keeps the window's border
    # (where scipy pads with "not background") away from every foreground pixel.
    window = _window(foreground, config.edge_band_px + 1)
    if window is not None:
        fg = foreground[window]
        if config.edge_band_px > 0:
            near_bg = ndimage.binary_dilation(background[window], iterations=config.edge_band_px)
            # A silhouette's outline seen from inside, and the codec's ringing just outside it.
            band = fg & near_bg
        else:
            band = np.zeros_like(fg)
        interior = fg & ~band
        verdicts = verdicts or _verdicts(bg8, palette_rgb, config)
        pixels = render[window]
        unexplained_here = unexplained[window]
        if interior.any():
            unexplained_here[interior] = verdicts.unexplained(pixels[interior], band=False)
        if band.any():
            unexplained_here[band] = verdicts.unexplained(pixels[band], band=True)

    if unexplained.any():
        labels, n = ndimage.label(unexplained, structure=np.ones((3, 3)))
        largest = int(np.bincount(labels.ravel())[1:].max()) if n else 0
    else:
        largest = 0

    similarity = None
    if source is not None:
        detail = _render_detail(render, diff > 0, bg8)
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
        self._verdicts = _verdicts(np.asarray(background_rgb8, dtype=np.int16), palette_rgb, config)

    def add(self, render: np.ndarray, source: np.ndarray | None) -> FrameLeak:
        index = self.frames
        if source is not None and source.shape != render.shape:
            self.problems.append(
                f"frame {index}: render {render.shape[1]}x{render.shape[0]} but source {source.shape[1]}x{source.shape[0]}"
            )
            source = None
        stats = analyse_frame(render, self.background_rgb8, self.palette_rgb, self.config, source, self._verdicts)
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
