"""The real detector on rendered estimator subjects: what it reports where the truth is known.

A keypoint detector does not mark anny's joints. BlazePose puts the ears on the head's surface,
a little inside anny's COCO ears, so an infant's head reads narrower, hence older, than it is
(on the fit-accuracy suite the estimator, right on anny's own 2D points, took a 0.8 m toddler
for 1.7 m on MediaPipe's). Noise alone cannot teach that: the offset is systematic and grows
with the head. So the subjects of :mod:`anonymizer.estimate.synthetic` (its own postures and
cameras, none of the demo's animations) are rendered photoreal-enough (skin, hair and clothes
from the demo, a textured backdrop or mat, random light and exposure), the keypoint stage's own
detector runs on each frame, and the pairs (true 2D, detected 2D) are kept for
:func:`anonymizer.estimate.detector_map.fit_map`.

This sits with the demo (it renders and detects: both are stages above the estimator); what it
produces reaches the estimator only as the fitted map and the residuals, small files shipped
with the weights.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from anonymizer.core.records import NUM_KEYPOINTS, Camera
from anonymizer.core.sealing import sealed

logger = logging.getLogger(__name__)

IMAGE_WIDTH, IMAGE_HEIGHT = 640, 480
# Focal lengths the frames are rendered with (one GL context each): the synthetic set's 40-90
# degree horizontal fields of view, in steps small enough that a body keeps its framing.
HARVEST_SUBJECTS = 1500
_FOCAL_BINS = tuple(320.0 / math.tan(math.radians(f) / 2) for f in (42.0, 50.0, 58.0, 66.0, 74.0, 82.0, 90.0))


@dataclass(frozen=True)
class DetectionPairs:
    """Detector output beside the truth, one frame per row.

    Attributes:
        true2d: (N, 23, 2) pixels, anny's keypoints projected.
        detected: (N, 23, 3) the detector's (x, y, confidence); NaN rows where it found nobody.
        age_years: (N,) the subjects' ages.
        posture: (N,) index into :data:`anonymizer.estimate.synthetic.POSTURES`.
    """

    true2d: np.ndarray
    detected: np.ndarray
    age_years: np.ndarray
    posture: np.ndarray

    @property
    def found(self) -> np.ndarray:
        return ~np.isnan(self.detected[:, 0, 0])

    def arrays(self) -> dict[str, np.ndarray]:
        return {"true2d": self.true2d, "detected": self.detected, "age_years": self.age_years, "posture": self.posture}


def _textures(rng: np.random.Generator) -> list:
    """A few brick walls and wooden floors, made once (each takes a second to synthesise)."""
    from anonymizer.demo.synth import brick_texture, plank_texture

    return [make(rng) for make in (brick_texture, plank_texture) for _ in range(3)]


def _backdrop(depth: float, focal: float, textures: list, rng: np.random.Generator):
    """A textured plane facing the camera at ``depth`` metres that fills the view: a wall behind
    a standing person, a mat or a cot's sheet under a lying one seen from above."""
    from anonymizer.render.offscreen import SurfaceMesh

    half_x = depth * (IMAGE_WIDTH / 2) / focal * 1.3 + 0.2
    half_y = depth * (IMAGE_HEIGHT / 2) / focal * 1.3 + 0.2
    quad = np.array([[-half_x, -half_y, depth], [half_x, -half_y, depth], [half_x, half_y, depth], [-half_x, half_y, depth]])
    faces = np.array([[0, 2, 1], [0, 3, 2]])
    if rng.uniform() < 0.3:
        return SurfaceMesh(quad, faces, rgb=tuple(float(c) for c in rng.uniform(0.2, 0.9, 3)))
    texture, (tile_x, tile_y) = textures[rng.integers(len(textures))]
    uv = np.stack([quad[:, 0] / tile_x, -quad[:, 1] / tile_y], 1)
    return SurfaceMesh(quad, faces, uv=uv, texture=texture)


def harvest_pairs(n_subjects: int, seed: int = 0, detector=None, progress: Callable[[int, int], None] | None = None) -> DetectionPairs:
    """Render ``n_subjects`` synthetic subjects (one frame each) and run the detector on them.

    Args:
        n_subjects: frames to make, one subject each.
        seed: drives the subjects (through the synthetic generator), colours, backdrops, lights.
        detector: a :class:`~anonymizer.detect.base.PoseDetector`; default the keypoint stage's.
        progress: called with (done, total) after each frame.
    """
    from anonymizer.body.registry import load_body_model
    from anonymizer.demo.synth import body_colours
    from anonymizer.estimate.synthetic import generate
    from anonymizer.render.offscreen import SceneLight, SceneRenderer, SurfaceMesh

    body = load_body_model("anny")
    # The regions of anny's topology are the same for every subject: find them once.
    regions = body.vertex_regions()
    body.vertex_regions = lambda: regions
    data = generate(n_subjects, windows_per_subject=1, frames=1, seed=seed, body=body)
    rng = np.random.default_rng(seed + 1)
    textures = _textures(rng)
    focal_bin = np.abs(np.log(data.focal[:, None] / np.array(_FOCAL_BINS)[None])).argmin(1)
    true2d = np.zeros((n_subjects, NUM_KEYPOINTS, 2))
    detected = np.full((n_subjects, NUM_KEYPOINTS, 3), np.nan)
    own = detector is None
    if own:
        from anonymizer.detect.registry import create_detector
        from anonymizer.keypoints.config import KeypointsConfig

        detector = create_detector(KeypointsConfig())
    faces = body.faces.numpy()
    done = 0
    try:
        for b, focal in enumerate(_FOCAL_BINS):
            members = np.flatnonzero(focal_bin == b)
            if len(members) == 0:
                continue
            camera = Camera(fx=focal, fy=focal, cx=IMAGE_WIDTH / 2, cy=IMAGE_HEIGHT / 2, width=IMAGE_WIDTH, height=IMAGE_HEIGHT)
            # One context per focal length; the light is drawn per bin, its strength per frame
            # through ambient share and exposure.
            key = np.array([rng.uniform(-0.8, 0.8), rng.uniform(-0.2, 0.9), rng.uniform(0.3, 1.0)])
            lights = (SceneLight(tuple(key / np.linalg.norm(key)), rng.uniform(0.35, 0.6)), SceneLight((0.0, 0.0, 1.0), rng.uniform(0.1, 0.3)))
            with SceneRenderer(camera, background_rgb=(0.5, 0.5, 0.5), ambient=rng.uniform(0.22, 0.45), lights=lights) as renderer:
                for start in range(0, len(members), 8):
                    batch = members[start : start + 8]
                    pheno = torch.as_tensor(data.phenotype[batch], dtype=body.dtype)
                    with torch.no_grad():
                        out = body.pose(
                            pheno,
                            torch.as_tensor(data.global_orient[batch, 0], dtype=body.dtype),
                            torch.zeros(len(batch), 3, dtype=body.dtype),
                            torch.as_tensor(data.body_pose[batch, 0], dtype=body.dtype),
                            vertices=True,
                        )
                    for k, index in enumerate(batch):
                        joints = data.keypoints3d[index, 0].astype(np.float64)  # (23, 3) placed in front of the camera
                        shift = joints.mean(0) - out.keypoints[k].double().numpy().mean(0)
                        verts = out.vertices[k].double().numpy() + shift
                        uv = joints[:, :2] / joints[:, 2:3] * focal + (camera.cx, camera.cy)
                        true2d[index] = uv
                        backdrop = _backdrop(float(verts[:, 2].max() + rng.uniform(0.05, 2.5)), focal, textures, rng)
                        colours = body_colours(body, pheno[k : k + 1].float(), rng)
                        image = renderer.render([backdrop, SurfaceMesh(verts, faces, vertex_rgb=colours)]).color
                        if rng.uniform() < 0.3:  # dim rooms and incubators, over-exposed windows
                            image = np.clip(image.astype(np.float32) * rng.uniform(0.3, 1.3), 0, 255).astype(np.uint8)
                        if hasattr(detector, "reset"):
                            detector.reset()
                        person = _matching(detector.detect(image), uv)
                        if person is not None:
                            detected[index] = np.asarray(person.keypoints, dtype=np.float64)
                        done += 1
                        if progress is not None:
                            progress(done, n_subjects)
    finally:
        if own:
            detector.close()
    return DetectionPairs(true2d=true2d, detected=detected, age_years=data.age_years.astype(np.float64), posture=data.posture.astype(np.int64))


def harvest(path: Path, subjects: int, seed: int, progress: Callable[[int, int], None] | None = None) -> DetectionPairs:
    """The pairs in ``path`` if it holds them, else harvested and written there."""
    if path.is_file():
        with np.load(path, allow_pickle=False) as data:
            return DetectionPairs(**{k: data[k] for k in data.files})
    pairs = harvest_pairs(subjects, seed=seed, progress=progress)
    # An open file, not the staging name: np.savez would add ".npz" to a name without it.
    with sealed(path) as staging, open(staging, "wb") as out:
        np.savez(out, **pairs.arrays())
    logger.info("wrote %s: %d frames, the detector found %d", path, len(pairs.found), int(pairs.found.sum()))
    return pairs


def fit_pairs(pairs: DetectionPairs, seed: int = 0):
    """The detector map of the keypoint stage's default detector, fitted on ``pairs``."""
    from anonymizer.estimate.detector_map import fit_map
    from anonymizer.keypoints.config import KeypointsConfig

    try:
        from importlib.metadata import version

        detector_version = f"mediapipe {version('mediapipe')}"
    except Exception:  # noqa: BLE001 - the version is a label; a missing one is not an error
        detector_version = "mediapipe"
    meta = {"detector": f"{KeypointsConfig().detector.value} ({detector_version})", "seed": seed, "made_by": "python -m anonymizer.demo.detections"}
    return fit_map(pairs.true2d, pairs.detected, seed=seed, meta=meta)


def _matching(people, uv: np.ndarray):
    """The detection whose box overlaps the true keypoints' box most (IoU >= 0.3), else None."""
    x0, y0 = uv.min(0)
    x1, y1 = uv.max(0)
    best, best_iou = None, 0.3
    for person in people:
        bx0, by0, bx1, by1 = person.box
        inter = max(0.0, min(x1, bx1) - max(x0, bx0)) * max(0.0, min(y1, by1) - max(y0, by0))
        union = (x1 - x0) * (y1 - y0) + (bx1 - bx0) * (by1 - by0) - inter
        iou = inter / union if union > 0 else 0.0
        if iou > best_iou:
            best, best_iou = person, iou
    return best


def main(argv: list[str] | None = None) -> int:
    """Harvest pairs (kept in an ``.npz``, reused when there) and fit the detector map on them."""
    import argparse
    import sys
    import time

    parser = argparse.ArgumentParser(prog="python -m anonymizer.demo.detections", description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--out", type=Path, required=True, help="the map to write (the package's: anonymizer/estimate/data/detector-map-mediapipe.json); the residuals go beside it"
    )
    parser.add_argument("--pairs", type=Path, required=True, help="the .npz of pairs: read when it exists, else harvested into it")
    parser.add_argument("--subjects", type=int, default=HARVEST_SUBJECTS)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s", stream=sys.stderr)
    torch.set_num_threads(1)
    last = {"t": 0.0}

    def progress(done: int, total: int) -> None:
        now = time.perf_counter()
        if done == total or now - last["t"] > 10:
            logger.info("rendering and detecting: %d/%d", done, total)
            last["t"] = now

    pairs = harvest(args.pairs, args.subjects, args.seed, progress)
    detector_map = fit_pairs(pairs, args.seed)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    detector_map.save(args.out)
    m = detector_map.meta
    logger.info("wrote %s: held-out offset %.4f -> %.4f body sizes", args.out, m["held_out_rms_identity_mean"], m["held_out_rms_mapped_mean"])
    from anonymizer.estimate.detector_map import RESIDUALS_NAME, DetectorResiduals

    residuals = DetectorResiduals.of_pairs(detector_map, pairs.true2d, pairs.detected, pairs.posture)
    residuals.save(args.out.with_name(RESIDUALS_NAME))
    logger.info("wrote %s: the detector's residuals on %d frames", args.out.with_name(RESIDUALS_NAME), len(residuals.posture))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
