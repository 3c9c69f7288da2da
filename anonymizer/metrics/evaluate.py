"""Compare a run's fits with ground truth.

Two kinds of truth are read:
- our synthetic ground-truth JSON (:class:`anonymizer.demo.synth.GroundTruth`): 3D joints, 2D
  keypoints and height per clip; gives MPJPE, PA-MPJPE, PCK, AHD and APHD;
- COCO keypoint JSON: ``annotations`` with 17 ``keypoints`` (x, y, v) and a ``bbox``; the
  ``image_id`` of each annotation is the 0-based frame index of the clip; gives PCK.

PCK is normalised by the larger side of the true person's 2D bounding box (the paper's
normaliser); the box of synthetic truth is that of its 23 projected keypoints.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from anonymizer.core.artifacts import MANIFEST_NAME, StageManifest
from anonymizer.core.errors import InputError
from anonymizer.fit.losses import project
from anonymizer.metrics.height import ahd_m, aphd_pct
from anonymizer.metrics.pose import BODY_JOINTS, mpjpe_mm, pa_mpjpe_mm, pck


def find_fit_dirs(work_dir: Path, clip_id: str) -> list[Path]:
    """Complete fit outputs of a clip under a run's ``work/`` folder, newest first."""
    found = []
    for manifest_path in (Path(work_dir) / "fit").glob(f"*/{MANIFEST_NAME}"):
        try:
            manifest = StageManifest.model_validate_json(manifest_path.read_text(encoding="utf-8"))
        except ValueError:
            continue
        if manifest.unit == clip_id:
            found.append(manifest_path.parent)
    return sorted(found, key=lambda p: p.stat().st_mtime, reverse=True)


def _longest_track(fit_dir: Path):
    from anonymizer.fit.stage import load_fit

    camera, tracks, frames = load_fit(fit_dir)
    if not tracks:
        return camera, None, {}
    track = max(tracks, key=lambda t: t.n_frames)
    records = {r.frame: r for r in frames if r.track_id == track.track_id}
    return camera, track, records


def _boxes(points: np.ndarray) -> np.ndarray:
    return np.concatenate([points.min(1), points.max(1)], axis=1)


def evaluate_synthetic(fit_dir: Path, truth) -> dict[str, float]:
    """Metrics of the longest fitted track against a synthetic clip's single person."""
    import torch

    camera, track, records = _longest_track(fit_dir)
    nan = float("nan")
    if track is None:
        return {"frames": 0, "pa_mpjpe_mm": nan, "mpjpe_mm": nan, "pck05": nan, "pck10": nan, "ahd_m": nan,
                "aphd_pct": nan, "height_error_cm": nan, "true_height_m": truth.height_m, "fitted_height_m": nan}
    gt = {f.frame: f for f in truth.frames}
    common = sorted(set(records) & set(gt))
    pred = np.stack([np.asarray(records[f].joints3d) for f in common])
    true = np.stack([np.asarray(gt[f].joints3d) for f in common])
    true_2d = np.stack([np.asarray(gt[f].keypoints2d) for f in common])
    pred_2d = project(torch.as_tensor(pred), camera.fx * track.focal_scale, camera.fy * track.focal_scale, camera.cx, camera.cy).numpy()
    body = list(BODY_JOINTS)
    return {
        "frames": len(common),
        "pa_mpjpe_mm": pa_mpjpe_mm(pred, true),
        "mpjpe_mm": mpjpe_mm(pred, true),
        "pck05": pck(pred_2d[:, body], true_2d[:, body], _boxes(true_2d), 0.05),
        "pck10": pck(pred_2d[:, body], true_2d[:, body], _boxes(true_2d), 0.1),
        "ahd_m": ahd_m([track.height_m], [truth.height_m]),
        "aphd_pct": aphd_pct([track.height_m], [truth.height_m]),
        "height_error_cm": (track.height_m - truth.height_m) * 100,
        "true_height_m": truth.height_m,
        "fitted_height_m": track.height_m,
        "height_sd_m": track.height_sd_m,
        "scale_cues": ",".join(track.scale_cues),
    }


def load_coco_keypoints(path: Path) -> dict[int, list[tuple[np.ndarray, np.ndarray]]]:
    """frame -> [(17x3 keypoints, bbox x0 y0 x1 y1)] from a COCO keypoint file."""
    try:
        data = json.loads(Path(path).read_text(encoding="utf-8"))
        out: dict[int, list] = {}
        for ann in data["annotations"]:
            kp = np.asarray(ann["keypoints"], dtype=np.float64).reshape(17, 3)
            x, y, w, h = ann["bbox"]
            out.setdefault(int(ann["image_id"]), []).append((kp, np.array([x, y, x + w, y + h], dtype=np.float64)))
        return out
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise InputError(path, f"not a COCO keypoint file ({type(exc).__name__}: {exc})") from exc


def evaluate_coco(fit_dir: Path, coco_path: Path) -> dict[str, float]:
    """PCK of the fitted tracks' projected COCO-17 keypoints against COCO ground truth.

    Each true person is matched to the fitted track whose projected box overlaps it most.
    """
    import torch

    from anonymizer.fit.stage import load_fit
    from anonymizer.detect.similarity import box_iou

    camera, tracks, frames = load_fit(fit_dir)
    scale = {t.track_id: t.focal_scale for t in tracks}
    truth = load_coco_keypoints(coco_path)
    by_frame: dict[int, list] = {}
    for r in frames:
        by_frame.setdefault(r.frame, []).append(r)
    preds, trues, boxes, valid = [], [], [], []
    for frame, people in sorted(truth.items()):
        fitted = by_frame.get(frame, [])
        projected = [
            project(torch.as_tensor(np.asarray(r.joints3d)[None]), camera.fx * scale[r.track_id], camera.fy * scale[r.track_id], camera.cx, camera.cy).numpy()[0, :17]
            for r in fitted
        ]
        for kp, box in people:
            if projected:
                iou = box_iou(box[None], _boxes(np.stack(projected)))[0]
                best = projected[int(np.argmax(iou))]
            else:
                best = np.full((17, 2), 1e9)
            preds.append(best)
            trues.append(kp[:, :2])
            boxes.append(box)
            valid.append(kp[:, 2] > 0)
    if not preds:
        return {"people": 0, "pck05": float("nan"), "pck10": float("nan")}
    p, t, b, v = np.stack(preds), np.stack(trues), np.stack(boxes), np.stack(valid)
    return {"people": len(preds), "pck05": pck(p, t, b, 0.05, v), "pck10": pck(p, t, b, 0.1, v)}
