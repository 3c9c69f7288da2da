"""The detector map: fitted robustly on pairs, invariant to the image frame, refusing bad files,
and (on the real detector) closer to where MediaPipe puts the keypoints than anny's own points."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from anonymizer.estimate.augment import corrupt, project
from anonymizer.estimate.detector_map import DetectorMap, fit_map, load_shipped_map
from anonymizer.estimate.synthetic import generate

EARS, NOSE = (3, 4), 0


@pytest.fixture(scope="module")
def body():
    from anonymizer.body.anny_model import AnnyBody

    return AnnyBody()


@pytest.fixture(scope="module")
def poses(body):
    data = generate(700, windows_per_subject=1, frames=1, seed=31, body=body)
    return project(torch.as_tensor(data.keypoints3d, dtype=torch.float64), torch.as_tensor(data.focal, dtype=torch.float64))[:, 0]


def _definition(true2d: torch.Tensor) -> torch.Tensor:
    """A made-up detector: ears pulled 30 % of the way to the nose, hips 4 % of the body up
    the torso (a linear function of the points, as the map assumes)."""
    out = true2d.clone()
    nose = true2d[:, NOSE]
    for ear in EARS:
        out[:, ear] = true2d[:, ear] + 0.3 * (nose - true2d[:, ear])
    torso = true2d[:, [5, 6]].mean(1) - true2d[:, [11, 12]].mean(1)
    for hip in (11, 12):
        out[:, hip] = true2d[:, hip] + 0.2 * torso
    return out


def _detections(true2d: torch.Tensor, seed: int) -> np.ndarray:
    """The made-up detector's points with a pixel of jitter, 5 % gross errors (a point on
    someone else) and 10 % points below the confidence floor."""
    rng = np.random.default_rng(seed)
    points = _definition(true2d).numpy() + rng.normal(0.0, 1.0, true2d.shape)
    size = np.ptp(true2d.numpy(), axis=1).max(-1)
    gross = rng.uniform(size=points.shape[:2]) < 0.05
    points[gross] += rng.choice([-1, 1], size=(int(gross.sum()), 2)) * 0.4 * size[np.nonzero(gross)[0], None]
    confidence = np.where(rng.uniform(size=points.shape[:2]) < 0.1, 0.1, 0.9)
    return np.concatenate([points, confidence[..., None]], -1)


def test_fit_recovers_a_detector_definition_through_noise_outliers_and_missing_points(poses):
    seen = poses[:600]
    detected = _detections(seen, seed=1)
    detected[::17] = np.nan  # frames where the detector found nobody
    fitted = fit_map(seen.numpy(), detected, seed=0)
    m = fitted.meta
    assert m["frames_found"] == len(seen) - len(range(0, len(seen), 17))
    # Held-out ears and hips: the identity misses by the definition, the map by the jitter alone
    # (a pixel per axis, in body sizes: bodies 100-400 px tall).
    size = np.ptp(seen.numpy(), axis=1).max(-1)
    jitter = float(np.sqrt(np.mean(2.0 / size**2)))
    for k in EARS + (11, 12):
        assert m["held_out_rms_mapped"][k] < 1.3 * jitter, (k, m["held_out_rms_mapped"][k], jitter)
        assert m["held_out_rms_identity"][k] > 2 * m["held_out_rms_mapped"][k], k
    # Fresh poses the fit never saw: the mapped points land on the definition within 1.5 % of the
    # body, ten times closer than anny's own points.
    fresh = poses[600:]
    truth = _definition(fresh)
    size = torch.as_tensor(np.ptp(fresh.numpy(), axis=1).max(-1))
    err_map = ((fitted.apply(fresh) - truth).norm(dim=-1) / size[:, None])[:, list(EARS)].mean()
    err_id = ((fresh - truth).norm(dim=-1) / size[:, None])[:, list(EARS)].mean()
    assert err_map < 0.015 and err_map < err_id / 4, (float(err_map), float(err_id))


@pytest.mark.parametrize("seed", [2, 3])
def test_map_holds_whatever_the_image_roll_scale_and_position(poses, seed):
    """Rolled by any angle, scaled and moved in the image, a body's mapped points move with it."""
    fitted = fit_map(poses.numpy(), _detections(poses, seed=seed), seed=seed)
    rng = np.random.default_rng(seed)
    angle = rng.uniform(-math.pi, math.pi)
    rot = torch.tensor([[math.cos(angle), -math.sin(angle)], [math.sin(angle), math.cos(angle)]], dtype=torch.float64)
    scale, shift = rng.uniform(0.3, 3.0), torch.as_tensor(rng.uniform(-400, 400, 2))
    moved = poses[:50] @ rot.T * scale + shift
    assert torch.allclose(fitted.apply(moved), fitted.apply(poses[:50]) @ rot.T * scale + shift, atol=1e-6 * scale * 1000)


def test_map_is_left_right_symmetric(poses):
    fitted = fit_map(poses.numpy(), _detections(poses, seed=4), seed=0)
    mirrored = poses[:40].clone()
    mirrored[..., 0] = -mirrored[..., 0]
    swap = [0, 2, 1, 4, 3, 6, 5, 8, 7, 10, 9, 12, 11, 14, 13, 16, 15, 18, 17, 20, 19, 22, 21]
    mirrored = mirrored[:, swap]
    back = fitted.apply(mirrored)[:, swap]
    back[..., 0] = -back[..., 0]
    assert torch.allclose(back, fitted.apply(poses[:40]), atol=1e-3)


def test_save_load_round_trip_and_refusals(poses, tmp_path):
    fitted = fit_map(poses.numpy(), _detections(poses, seed=5), seed=0, meta={"detector": "made-up"})
    path = tmp_path / "map.json"
    fitted.save(path)
    loaded = DetectorMap.load(path)
    assert loaded.meta["detector"] == "made-up"
    assert torch.allclose(loaded.apply(poses[:5]), fitted.apply(poses[:5]), atol=1e-3)
    body = json.loads(path.read_text())
    for damage, message in (
        (lambda b: b.update(format_version=99), "format"),
        (lambda b: b.update(weights=b["weights"][:-1]), "shape"),
        (lambda b: b["weights"][3].__setitem__(2, float("nan")), "finite"),
    ):
        broken = json.loads(json.dumps(body))
        damage(broken)
        bad = tmp_path / "bad.json"
        bad.write_text(json.dumps(broken))
        with pytest.raises(ValueError, match=message):
            DetectorMap.load(bad)


def test_training_noise_moves_points_through_the_map(body):
    """With the shipped map, training windows show MediaPipe's ears: closer together (relative
    to the shoulders) than anny's own, in most windows."""
    data = generate(200, windows_per_subject=1, frames=1, seed=8, body=body)
    kp3d, focal = torch.as_tensor(data.keypoints3d), torch.as_tensor(data.focal)
    plain, _ = corrupt(kp3d, focal, torch.Generator().manual_seed(3), strength=0.0)
    mapped, _ = corrupt(kp3d, focal, torch.Generator().manual_seed(3), strength=0.0, detector_map=load_shipped_map())

    def ears_over_shoulders(points):
        ears = (points[:, 0, 3, :2] - points[:, 0, 4, :2]).norm(dim=-1)
        return ears / (points[:, 0, 5, :2] - points[:, 0, 6, :2]).norm(dim=-1).clamp(min=1.0)

    ratio = ears_over_shoulders(mapped) / ears_over_shoulders(plain)
    assert float((ratio < 0.97).float().mean()) > 0.6, ratio


def test_shipped_map_brings_anny_points_to_the_real_detectors(tmp_path):
    """Fresh rendered subjects (a seed the map never saw) through the keypoint stage's own
    MediaPipe detector: the shipped map's points lie closer to its detections than anny's own,
    at the face and hips where the definitions differ most."""
    from anonymizer.demo.detections import harvest_pairs

    pairs = harvest_pairs(14, seed=4321)
    found = pairs.found
    assert found.sum() >= 8, found
    true2d = torch.as_tensor(pairs.true2d[found])
    detected = torch.as_tensor(pairs.detected[found][..., :2])
    size = torch.as_tensor(np.ptp(pairs.true2d[found], axis=1).max(-1))
    mapped = load_shipped_map().apply(true2d)
    parts = [1, 2, 3, 4, 11, 12]

    def offset(points):
        d = (points - detected).norm(dim=-1) / size[:, None]
        return float(d[:, parts].clamp(max=0.12).mean())  # a point on the wrong side is not a definition

    assert offset(mapped) < 0.8 * offset(true2d), (offset(mapped), offset(true2d))


@pytest.mark.slow
def test_the_training_command_regenerates_pairs_map_residuals_and_weights(tmp_path):
    """`anonymizer estimator train --redetect N` at a small scale: renders and detects, fits the
    map and the residuals beside the weights, trains with them and says so in the sidecar."""
    from typer.testing import CliRunner

    from anonymizer.cli import app
    from anonymizer.estimate.detector_map import MAP_NAME, RESIDUALS_NAME, DetectorResiduals
    from anonymizer.estimate.model import KeypointEstimator

    out = tmp_path / "est"
    result = CliRunner().invoke(app, ["estimator", "train", "--out", str(out), "--subjects", "24", "--epochs", "1", "--redetect", "10", "--cache", str(tmp_path / "cache")])
    assert result.exit_code == 0, result.output
    detector_map = DetectorMap.load(out / MAP_NAME)
    assert detector_map.meta["frames"] == 10 and 5 <= detector_map.meta["frames_found"] <= 10
    residuals = DetectorResiduals.load(out / RESIDUALS_NAME)
    assert len(residuals.posture) == detector_map.meta["frames_found"]
    meta = KeypointEstimator.load(out / "aionhmr-b-kp.safetensors").meta
    assert meta["detector_map"]["frames_found"] == detector_map.meta["frames_found"]
    assert meta["detector_residual_frames"] == len(residuals.posture)
    assert (tmp_path / "cache" / "detector-pairs-10-0.npz").is_file()


def test_residuals_file_refusals(tmp_path):
    good = tmp_path / "r.npz"
    np.savez(good, offsets=np.zeros((3, 23, 2), np.float32), confidence=np.ones((3, 23), np.float32), posture=np.zeros(3, np.int16))
    from anonymizer.estimate.detector_map import DetectorResiduals

    assert len(DetectorResiduals.load(good).posture) == 3
    np.savez(tmp_path / "short.npz", offsets=np.zeros((3, 22, 2), np.float32), confidence=np.ones((3, 23), np.float32), posture=np.zeros(3, np.int16))
    with pytest.raises(ValueError, match="shapes"):
        DetectorResiduals.load(tmp_path / "short.npz")
    np.savez(tmp_path / "missing.npz", offsets=np.zeros((3, 23, 2), np.float32), posture=np.zeros(3, np.int16))
    with pytest.raises(ValueError, match="without"):
        DetectorResiduals.load(tmp_path / "missing.npz")


def test_training_windows_take_real_residuals(body):
    """With the shipped residuals, about MAPPED_SHARE x RESIDUAL_SHARE of the windows carry a real
    MediaPipe frame's errors: its confidences (MediaPipe has no small-toe points: they come as
    missing) and offsets that are not the drawn noise."""
    from anonymizer.estimate.augment import MAPPED_SHARE, RESIDUAL_SHARE
    from anonymizer.estimate.detector_map import load_shipped_residuals

    data = generate(300, windows_per_subject=1, frames=2, seed=9, body=body)
    kp3d, focal = torch.as_tensor(data.keypoints3d), torch.as_tensor(data.focal)
    posture = torch.as_tensor(data.posture.astype(np.int64))
    points, _ = corrupt(kp3d, focal, torch.Generator().manual_seed(5), detector_map=load_shipped_map(), residuals=load_shipped_residuals(), posture=posture)
    toes_missing = (points[:, 0, 19:21, 2] < 0.3).all(-1).float().mean()
    expected = MAPPED_SHARE * RESIDUAL_SHARE
    # Drawn noise hides feet in 20 % of the windows too (detectors without foot points).
    assert expected - 0.1 < float(toes_missing) < expected + 0.2 + 0.1, float(toes_missing)


def test_harvested_pairs_are_written_whole_and_read_back(tmp_path, monkeypatch):
    """The pairs file is sealed (no staging left, no half file if the write fails) and a second
    call reads it instead of harvesting again."""
    from anonymizer.demo import detections

    rng = np.random.default_rng(3)
    detected = rng.normal(size=(5, 23, 3))
    detected[2] = np.nan
    pairs = detections.DetectionPairs(true2d=rng.normal(size=(5, 23, 2)), detected=detected, age_years=rng.uniform(0, 80, 5), posture=np.arange(5))
    calls = []
    monkeypatch.setattr(detections, "harvest_pairs", lambda subjects, seed, progress=None: calls.append(subjects) or pairs)
    path = tmp_path / "pairs.npz"
    first = detections.harvest(path, 5, seed=0)
    again = detections.harvest(path, 5, seed=0)
    assert calls == [5]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["pairs.npz"]
    for got in (first, again):
        for key, value in pairs.arrays().items():
            np.testing.assert_array_equal(getattr(got, key), value)

    def broken(out, **arrays):
        out.write(b"PK-partial")
        raise OSError("disk full")

    monkeypatch.setattr(detections.np, "savez", broken)
    other = tmp_path / "other.npz"
    with pytest.raises(OSError, match="disk full"):
        detections.harvest(other, 5, seed=0)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["pairs.npz"]
