"""Which of a track's detected keypoints the fit may trust, before and while it fits them.

A detector's errors are not small jitter the robust loss can absorb: it swaps left and right,
snaps a limb to the person beside, or throws a wrist across the image for one frame. The data
term is strong next to the smoothness and pose priors (it must be, to follow real motion), so a
fit that trusts those points bends the body to meet them. Screening works on what the detections
themselves say (:func:`screen_keypoints`): points out of the image or below the confidence floor
carry no weight, a frame whose left and right sides fit their temporal neighbours better
exchanged is exchanged back, and a point far from where its neighbours in time put it is
down-weighted. :func:`residual_weights` then down-weights what the fitted body cannot explain.

Pure numpy and torch functions; shapes in the docstrings.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np
import torch

# KEYPOINT_NAMES order: each point's mirror image (nose to nose, left eye to right eye, ...).
MIRROR = (0, 2, 1, 4, 3, 6, 5, 8, 7, 10, 9, 12, 11, 14, 13, 16, 15, 18, 17, 20, 19, 22, 21)
# Groups a detector exchanges left for right together: the whole body (it took the person to
# face the other way), the arms, the legs with their feet.
SWAP_GROUPS = (
    ("body", tuple(k for k in range(23) if MIRROR[k] != k)),
    ("arms", (7, 8, 9, 10)),
    ("legs", (13, 14, 15, 16, 17, 18, 19, 20, 21, 22)),
)
_MAX_OFFSET = 3  # frames either side a point's temporal reference is drawn from
_SIZE_HALF_WINDOW = 7
_TYPICAL_FACTOR = 6.0  # the temporal test's scale, at least, in multiples of a point's median distance  # frames either side over which the person's 2D size is a median


@dataclass
class ScreenedKeypoints:
    """A track's keypoints as the fit should see them (numpy)."""

    uv: np.ndarray  # (T, K, 2) pixels, left and right exchanged back where a frame had them swapped
    weight: np.ndarray  # (T, K) data weight in [0, 1]: confidence times temporal consistency; 0 = not used
    in_frame: np.ndarray  # (T, K) bool, the point lies inside the image
    size_px: np.ndarray  # (T,) the person's 2D size (larger side of the box of usable points, a running median)
    swapped: dict[str, int]  # frames exchanged back, per group name

    def take(self, index) -> "ScreenedKeypoints":
        """The frames ``index`` (a slice or an index array) selects."""
        return ScreenedKeypoints(self.uv[index], self.weight[index], self.in_frame[index], self.size_px[index], self.swapped)


def tukey_weight(distance: np.ndarray | torch.Tensor, scale: float | np.ndarray | torch.Tensor):
    """Tukey's bisquare weight (1 - (d/c)^2)^2 for d < c, 0 beyond: 1 at 0, exactly 0 past ``scale``."""
    u = distance / scale
    if isinstance(u, torch.Tensor):
        return ((1 - u**2).clamp(min=0.0)) ** 2
    return np.clip(1 - u**2, 0.0, None) ** 2


def person_size_px(uv: np.ndarray, usable: np.ndarray) -> np.ndarray:
    """(T,) larger side of the box around each frame's usable points of (T, K, 2) ``uv``, as a
    running median over frames (a limb snapped to someone else must not inflate it); 1 px at least."""
    big = 1e9
    lo = np.where(usable[..., None], uv, big).min(1)
    hi = np.where(usable[..., None], uv, -big).max(1)
    size = np.where(usable.sum(1) >= 2, (hi - lo).max(-1), np.nan)
    out = np.empty(len(size))
    for t in range(len(size)):
        window = size[max(0, t - _SIZE_HALF_WINDOW) : t + _SIZE_HALF_WINDOW + 1]
        out[t] = np.nanmedian(window) if np.isfinite(window).any() else np.nan
    fallback = np.nanmedian(out) if np.isfinite(out).any() else 1.0
    return np.maximum(np.where(np.isfinite(out), out, fallback), 1.0)


def temporal_reference(uv: np.ndarray, usable: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Where each point's neighbours in time put it, without looking at the point itself.

    Every pair of usable frames t-a, t+b (a, b = 1..3) predicts the point at t by linear
    interpolation (so steady motion is no outlier); the componentwise median of the predictions
    is the reference, so one or two bad neighbours do not move it. Where fewer than three pairs
    exist (the ends of a track), the neighbours' own positions stand in.

    Args:
        uv: (T, K, 2) pixels.
        usable: (T, K) bool.
    Returns:
        ((T, K, 2) reference pixels, (T, K) bool where a reference exists).
    """
    frames = uv.shape[0]
    preds, valid = [], []
    for a in range(1, _MAX_OFFSET + 1):
        for b in range(1, _MAX_OFFSET + 1):
            p = np.full(uv.shape, np.nan)
            v = np.zeros(usable.shape, dtype=bool)
            if frames > a + b:
                lo, hi = uv[: frames - a - b], uv[a + b :]
                ok = usable[: frames - a - b] & usable[a + b :]
                p[a : frames - b] = lo + (hi - lo) * (a / (a + b))
                v[a : frames - b] = ok
            preds.append(p)
            valid.append(v)
    pairs = np.stack(valid).sum(0)
    for a in range(1, _MAX_OFFSET + 1):
        for sign in (-1, 1):
            p = np.full(uv.shape, np.nan)
            v = np.zeros(usable.shape, dtype=bool)
            if frames > a:
                if sign < 0:
                    p[a:], v[a:] = uv[:-a], usable[:-a]
                else:
                    p[:-a], v[:-a] = uv[a:], usable[a:]
            preds.append(p)
            valid.append(v & (pairs < 3))
    stacked = np.stack(preds)  # (P, T, K, 2)
    mask = np.stack(valid)  # (P, T, K)
    stacked[~mask] = np.nan
    count = mask.sum(0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN slices: no reference there, masked below
        ref = np.nanmedian(stacked, axis=0)
    return np.nan_to_num(ref), count >= 3


def _fix_swaps(uv: np.ndarray, conf: np.ndarray, usable: np.ndarray, size: np.ndarray, min_gain: float) -> dict[str, int]:
    """Exchange left and right back (points and confidences, in place) in frames where the exchanged group lies nearer
    its temporal reference: at most half as far and by ``min_gain`` of the person's size per
    point. Groups are tried whole body first; both sides of a pair must be usable."""
    counts = {name: 0 for name, _ in SWAP_GROUPS}
    for name, group in SWAP_GROUPS:
        ref, has_ref = temporal_reference(uv, usable)
        for t in range(uv.shape[0]):
            pts = [k for k in group if usable[t, k] and usable[t, MIRROR[k]] and has_ref[t, k] and has_ref[t, MIRROR[k]]]
            if len(pts) < 2:
                continue
            cap = size[t]  # a point farther than the person's size is no better for being farther
            asis = np.minimum(np.linalg.norm(uv[t, pts] - ref[t, pts], axis=-1), cap).sum()
            mirrored = [MIRROR[k] for k in pts]
            swapped = np.minimum(np.linalg.norm(uv[t, mirrored] - ref[t, pts], axis=-1), cap).sum()
            if swapped < 0.5 * asis and asis - swapped > min_gain * size[t] * len(pts):
                # ``pts`` holds both sides of each pair, so this exchanges them.
                uv[t, pts] = uv[t, mirrored].copy()
                conf[t, pts] = conf[t, mirrored].copy()
                counts[name] += 1
    return counts


def screen_keypoints(
    keypoints: np.ndarray, width: int, height: int, *, min_confidence: float, temporal_scale: float, swap_gain: float
) -> ScreenedKeypoints:
    """The data weights and corrected positions of a track's keypoints.

    Args:
        keypoints: (T, K, 3) detected (x px, y px, confidence), frames in time order.
        width, height: the image, pixels; points outside it are not used (a detector's guess
            at a leg below the frame edge is noise the fit must not follow).
        min_confidence: points below carry no weight.
        temporal_scale: a point this far from its temporal reference, as a fraction of the
            person's size, gets weight 0 (Tukey's bisquare below); 0 turns the test off.
        swap_gain: per point, how much nearer (fraction of the size) an exchanged left/right
            group must lie to its reference for the frame to be exchanged back; 0 turns it off.
    """
    keypoints = np.asarray(keypoints, dtype=np.float64)
    uv = keypoints[..., :2].copy()
    conf = keypoints[..., 2].copy()
    finite = np.isfinite(uv).all(-1) & np.isfinite(conf)
    uv = np.nan_to_num(uv)
    in_frame = finite & (uv[..., 0] >= 0) & (uv[..., 0] <= width) & (uv[..., 1] >= 0) & (uv[..., 1] <= height)
    usable = in_frame & (conf >= min_confidence)
    size = person_size_px(uv, usable)
    swapped = {name: 0 for name, _ in SWAP_GROUPS}
    if swap_gain > 0 and uv.shape[0] >= 3:
        swapped = _fix_swaps(uv, conf, usable, size, swap_gain)
    weight = np.where(usable, conf, 0.0)
    if temporal_scale > 0 and uv.shape[0] >= 3:
        ref, has_ref = temporal_reference(uv, usable)
        distance = np.linalg.norm(uv - ref, axis=-1) / size[:, None]  # (T, K) fractions of the size
        # Fast limbs at a low frame rate (a walker's feet at 8 fps) stray from any interpolation
        # of their neighbours as a matter of course: the scale grows with each point's own
        # typical (median) distance over the track, so only what stands out from that is cut.
        typical = np.array([np.median(distance[has_ref[:, k], k]) if has_ref[:, k].any() else 0.0 for k in range(distance.shape[1])])
        scale = np.maximum(temporal_scale, _TYPICAL_FACTOR * typical)
        consistent = np.where(has_ref, tukey_weight(distance, scale[None, :]), 1.0)
        weight = weight * consistent
    return ScreenedKeypoints(uv=uv, weight=weight, in_frame=in_frame, size_px=size, swapped=swapped)


def residual_weights(projected: torch.Tensor, observed: torch.Tensor, size_px: torch.Tensor, scale: float) -> torch.Tensor:
    """(B, K) Tukey weights of the fitted body's (B, K, 2) projection against the (B, K, 2)
    points it was fitted to: 0 for a point farther than ``scale`` times the (B,) person size."""
    distance = ((projected - observed) ** 2).sum(-1).sqrt()
    return tukey_weight(distance, scale * size_px[:, None])
