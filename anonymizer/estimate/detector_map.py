"""Where the real detector puts anny's keypoints: a linear map learned from its detections.

A detector marks its own idea of each keypoint, not anny's joint: BlazePose's ears sit on the
head's surface inside anny's COCO ears, its hips higher, its feet elsewhere, and the offsets
scale with the body's proportions (a big infant head moves the ears more). The map is fitted on
pairs of true and detected 2D keypoints of rendered synthetic subjects
(:mod:`anonymizer.demo.detections`), in a frame of the true keypoints themselves (turned upright,
centred, divided by the body's size), so it holds whatever the distance, the roll or the image
size: the detected offset of every point, as a linear function of where all the true points are.
Training draws detector-like noise on top of the mapped points
(:func:`anonymizer.estimate.augment.corrupt`), so the estimator reads proportions the way the
detector will show them.

Fitting is robust and symmetric: left/right mirrored copies of every pair enter the fit (a
detector's definition of a left ear is its right ear's mirrored), points below the confidence
floor and gross errors (a limb on the wrong side, on the wrong person: the noise model's
business, not the definition's) are left out, and the ridge's strength is chosen on held-out
frames.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from anonymizer.core.records import NUM_KEYPOINTS
from anonymizer.core.sealing import sealed, write_text_sealed

MAP_FORMAT_VERSION = 1
MAP_NAME = "detector-map-mediapipe.json"
RESIDUALS_NAME = "detector-residuals-mediapipe.npz"
_SHOULDERS, _HIPS = (5, 6), (11, 12)
# Left/right pairs of KEYPOINT_NAMES (COCO-17 and six foot points).
_PAIRS = ((1, 2), (3, 4), (5, 6), (7, 8), (9, 10), (11, 12), (13, 14), (15, 16), (17, 18), (19, 20), (21, 22))
_MIRROR = list(range(NUM_KEYPOINTS))
for _a, _b in _PAIRS:
    _MIRROR[_a], _MIRROR[_b] = _b, _a
# A detected point further than this from the true one (in body sizes) is an error, not a definition.
GROSS_ERROR = 0.12
_RIDGE_CHOICES = (1e-4, 1e-3, 1e-2, 1e-1, 1.0)


def body_frame(points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The upright frame of (..., 23, 2) true keypoints: (centre (..., 2), rotation (..., 2, 2)
    taking image offsets to upright ones, size (...,) the larger side of the upright box)."""
    axis = points[..., list(_SHOULDERS), :].mean(-2) - points[..., list(_HIPS), :].mean(-2)
    up = axis / axis.norm(dim=-1, keepdim=True).clamp(min=1e-9)
    cos, sin = -up[..., 1], -up[..., 0]
    rot = torch.stack([torch.stack([cos, -sin], -1), torch.stack([sin, cos], -1)], -2)
    turned = points @ rot.transpose(-1, -2)
    lo, hi = turned.amin(-2), turned.amax(-2)
    centre = ((lo + hi) / 2)[..., None, :] @ rot  # back to image offsets
    size = (hi - lo).amax(-1).clamp(min=1e-6)
    return centre[..., 0, :], rot, size


def to_body(points: torch.Tensor, frame) -> torch.Tensor:
    centre, rot, size = frame
    return (points - centre[..., None, :]) @ rot.transpose(-1, -2) / size[..., None, None]


def from_body(points: torch.Tensor, frame) -> torch.Tensor:
    centre, rot, size = frame
    return points * size[..., None, None] @ rot + centre[..., None, :]


@dataclass(frozen=True)
class DetectorMap:
    """Detected = true + W [true, 1], in the true points' upright body frame.

    Attributes:
        weights: (46, 47) float64: rows the (x, y) offsets of the 23 points, columns the 46
            upright coordinates of the true points and a constant.
        meta: how it was made and how well it does (see :func:`fit_map`).
    """

    weights: np.ndarray
    meta: dict

    def apply(self, uv: torch.Tensor) -> torch.Tensor:
        """(..., 23, 2) pixels of anny's keypoints -> where the detector would put them."""
        frame = body_frame(uv)
        upright = to_body(uv, frame)
        flat = torch.cat([upright.flatten(-2), torch.ones_like(upright[..., 0, :1])], -1)
        offset = flat @ torch.as_tensor(self.weights, dtype=uv.dtype).T
        return from_body(upright + offset.unflatten(-1, (NUM_KEYPOINTS, 2)), frame)

    def save(self, path: Path) -> None:
        body = {"format_version": MAP_FORMAT_VERSION, "meta": self.meta, "weights": np.round(self.weights, 6).tolist()}
        write_text_sealed(path, json.dumps(body, indent=1, sort_keys=True) + "\n")

    @classmethod
    def load(cls, path: Path) -> "DetectorMap":
        body = json.loads(Path(path).read_text(encoding="utf-8"))
        if body.get("format_version") != MAP_FORMAT_VERSION:
            raise ValueError(f"{path}: detector map format {body.get('format_version')!r}, expected {MAP_FORMAT_VERSION}")
        weights = np.asarray(body["weights"], dtype=np.float64)
        if weights.shape != (NUM_KEYPOINTS * 2, NUM_KEYPOINTS * 2 + 1) or not np.isfinite(weights).all():
            raise ValueError(f"{path}: detector map weights of shape {weights.shape}, expected (46, 47) finite numbers")
        return cls(weights=weights, meta=body["meta"])


def _mirrored(points: np.ndarray) -> np.ndarray:
    """(N, 23, C) points mirrored left-right (x negated about 0, left and right swapped)."""
    out = points[:, _MIRROR].copy()
    out[..., 0] = -out[..., 0]
    return out


def _upright_pairs(true2d: np.ndarray, detected: np.ndarray, min_confidence: float):
    """Upright true points (N, 23, 2), offsets (N, 23, 2) and which offsets count (N, 23)."""
    true = torch.as_tensor(true2d, dtype=torch.float64)
    frame = body_frame(true)
    upright = to_body(true, frame).numpy()
    offset = to_body(torch.as_tensor(detected[..., :2], dtype=torch.float64), frame).numpy() - upright
    usable = (detected[..., 2] >= min_confidence) & (np.linalg.norm(offset, axis=-1) < GROSS_ERROR)
    return upright, offset, usable


def _solve(x: np.ndarray, y: np.ndarray, usable: np.ndarray, ridge: float) -> np.ndarray:
    """Per output coordinate, ridge least squares over the rows where its point counts."""
    design = np.concatenate([x.reshape(len(x), -1), np.ones((len(x), 1))], 1)
    weights = np.zeros((NUM_KEYPOINTS * 2, design.shape[1]))
    penalty = ridge * np.eye(design.shape[1])
    penalty[-1, -1] = 0.0  # the mean offset is not shrunk
    for j in range(NUM_KEYPOINTS):
        rows = design[usable[:, j]]
        if len(rows) < design.shape[1]:
            continue
        gram = rows.T @ rows / len(rows) + penalty
        for c in range(2):
            weights[2 * j + c] = np.linalg.solve(gram, rows.T @ y[usable[:, j], j, c] / len(rows))
    return weights


def _rms(residual: np.ndarray, usable: np.ndarray) -> np.ndarray:
    """(23,) RMS length of the usable residuals per point, in body sizes."""
    sq = (residual**2).sum(-1)
    return np.sqrt((sq * usable).sum(0) / np.maximum(usable.sum(0), 1))


def fit_map(true2d: np.ndarray, detected: np.ndarray, *, min_confidence: float = 0.3, holdout: float = 0.2, seed: int = 0, meta: dict | None = None) -> DetectorMap:
    """Fit the map on pairs (frames where the detector found nobody are NaN and left out).

    Args:
        true2d: (N, 23, 2) pixels.
        detected: (N, 23, 3) pixels and confidence.
    Returns:
        The map refitted on every frame with the ridge the held-out frames chose; its meta
        holds the held-out RMS offset per point before (identity) and after, in body sizes.
    """
    found = np.isfinite(detected).all((1, 2))
    upright, offset, usable = _upright_pairs(true2d[found], detected[found], min_confidence)
    order = np.random.default_rng(seed).permutation(len(upright))
    n_val = max(1, int(round(holdout * len(upright))))
    val, train = order[:n_val], order[n_val:]

    def both(index):
        x = np.concatenate([upright[index], _mirrored(upright[index])])
        y = np.concatenate([offset[index], _mirrored(offset[index])])
        return x, y, np.concatenate([usable[index], usable[index][:, _MIRROR]])

    def residual(weights, index):
        flat = np.concatenate([upright[index].reshape(len(index), -1), np.ones((len(index), 1))], 1)
        return offset[index] - (flat @ weights.T).reshape(len(index), NUM_KEYPOINTS, 2)

    scores = {}
    for ridge in _RIDGE_CHOICES:
        w = _solve(*both(train), ridge)
        scores[ridge] = float(_rms(residual(w, val), usable[val]).mean())
    ridge = min(scores, key=scores.get)
    held_out = _solve(*both(train), ridge)
    before = _rms(offset[val], usable[val])
    after = _rms(residual(held_out, val), usable[val])
    weights = _solve(*both(np.arange(len(upright))), ridge)
    info = dict(meta or {})
    info.update(
        frames=int(len(found)),
        frames_found=int(found.sum()),
        ridge=ridge,
        min_confidence=min_confidence,
        held_out_frames=int(n_val),
        held_out_rms_identity=[round(float(v), 4) for v in before],
        held_out_rms_mapped=[round(float(v), 4) for v in after],
        held_out_rms_identity_mean=round(float(before.mean()), 4),
        held_out_rms_mapped_mean=round(float(after.mean()), 4),
    )
    return DetectorMap(weights=weights, meta=info)


def shipped_map_path() -> Path:
    from importlib import resources

    return Path(str(resources.files("anonymizer.estimate").joinpath("data", MAP_NAME)))


def load_shipped_residuals() -> "DetectorResiduals":
    """The default detector's residuals on rendered subjects, shipped with the weights."""
    return DetectorResiduals.load(shipped_map_path().with_name(RESIDUALS_NAME))


def load_shipped_map() -> DetectorMap:
    """The map of the keypoint stage's default detector (MediaPipe), shipped with the weights."""
    return DetectorMap.load(shipped_map_path())



@dataclass(frozen=True)
class DetectorResiduals:
    """What the map leaves: the detector's own errors on rendered subjects, kept whole.

    A detector's errors are not independent jitter per point: a lying infant's arms go wrong
    together, a face turned away moves every face point, its confidences fall in patterns. Each
    training window drawn with residuals takes one real frame's residual vector (all 23 points and
    their confidences, in the body frame) of a subject in the same posture, so the estimator sees
    the detector's errors as they come.

    Attributes:
        offsets: (M, 23, 2) detected minus mapped points, in the true points' body frame.
        confidence: (M, 23) the detector's confidences.
        posture: (M,) index into :data:`anonymizer.estimate.synthetic.POSTURES`.
    """

    offsets: np.ndarray
    confidence: np.ndarray
    posture: np.ndarray

    @classmethod
    def of_pairs(cls, detector_map: DetectorMap, true2d: np.ndarray, detected: np.ndarray, posture: np.ndarray) -> "DetectorResiduals":
        found = np.isfinite(detected).all((1, 2))
        true = torch.as_tensor(true2d[found], dtype=torch.float64)
        frame = body_frame(true)
        offsets = to_body(torch.as_tensor(detected[found][..., :2], dtype=torch.float64), frame) - to_body(detector_map.apply(true), frame)
        return cls(offsets=offsets.numpy().astype(np.float32), confidence=detected[found][..., 2].astype(np.float32), posture=posture[found].astype(np.int16))

    def save(self, path: Path) -> None:
        # An open file, not the staging name: np.savez would add ".npz" to a name without it.
        with sealed(path) as staging, open(staging, "wb") as out:
            np.savez(out, offsets=self.offsets, confidence=self.confidence, posture=self.posture)

    @classmethod
    def load(cls, path: Path) -> "DetectorResiduals":
        with np.load(path, allow_pickle=False) as data:
            try:
                out = cls(offsets=data["offsets"], confidence=data["confidence"], posture=data["posture"])
            except KeyError as exc:
                raise ValueError(f"{path}: detector residuals without {exc}") from exc
        m = len(out.posture)
        if out.offsets.shape != (m, NUM_KEYPOINTS, 2) or out.confidence.shape != (m, NUM_KEYPOINTS) or not np.isfinite(out.offsets).all():
            raise ValueError(f"{path}: detector residuals of shapes {out.offsets.shape}, {out.confidence.shape} for {m} frames")
        return out

    def draw(self, posture: torch.Tensor, generator: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
        """(offsets (N, 23, 2), confidence (N, 23)) of random frames in each window's posture (any
        posture where the harvest has none of it)."""
        table = torch.as_tensor(self.posture.astype(np.int64))
        pick = torch.empty(len(posture), dtype=torch.long)
        u = torch.rand(len(posture), generator=generator, dtype=torch.float64)
        for p in torch.unique(posture).tolist():
            members = torch.nonzero(table == p).flatten()
            if len(members) == 0:
                members = torch.arange(len(table))
            rows = torch.nonzero(posture == p).flatten()
            pick[rows] = members[(u[rows] * len(members)).long().clamp(max=len(members) - 1)]
        return torch.as_tensor(self.offsets)[pick], torch.as_tensor(self.confidence)[pick]
