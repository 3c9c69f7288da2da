"""Fit stage unit: AionHMR-a on every track of one clip."""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import torch

from anonymizer.body.anny_model import PHENOTYPE_LABELS, AnnyBody
from anonymizer.core.artifacts import write_json_atomic
from anonymizer.core.errors import StageError
from anonymizer.core.pseudonym import subject_pseudonym
from anonymizer.core.records import FitFrame, FitTrack, TrackedFrame, read_jsonl, write_jsonl
from anonymizer.fit.aionhmr import default_camera, fit_track
from anonymizer.ingest.stage import load_clip
from anonymizer.track.stage import TRACKS_FILE

logger = logging.getLogger(__name__)

CODE_VERSION = "1"
TRACKS_JSON = "tracks.json"
FRAMES_FILE = "frames.jsonl"
CAMERA_FILE = "camera.json"


def _interpolate(frames: np.ndarray, known: np.ndarray, values: np.ndarray) -> np.ndarray:
    """Linear interpolation of (T_known, ...) values at ``frames`` (held constant past the ends)."""
    flat = values.reshape(len(known), -1)
    out = np.stack([np.interp(frames, known, flat[:, j]) for j in range(flat.shape[1])], axis=1)
    return out.reshape((len(frames),) + values.shape[1:])


def run(spec, folder: Path, progress) -> dict:
    config = spec.config
    clip = load_clip(spec.input_dir("ingest"))
    camera = default_camera(clip.width, clip.height, config)
    write_json_atomic(folder / CAMERA_FILE, camera)
    min_frames = spec.pipeline.track.min_track_frames

    per_track: dict[int, dict[int, np.ndarray]] = {}
    for frame in read_jsonl(spec.input_dir("track") / TRACKS_FILE, TrackedFrame):
        for tracked in frame.persons:
            per_track.setdefault(tracked.track_id, {})[frame.frame] = np.asarray(tracked.person.keypoints)

    body = AnnyBody(device=config.device)
    tracks: list[FitTrack] = []
    records: list[FitFrame] = []
    for track_id in sorted(per_track):
        observations = per_track[track_id]
        if len(observations) < min_frames:
            continue
        usable = {
            f: kp for f, kp in sorted(observations.items())
            if int((kp[:, 2] >= config.min_keypoint_confidence).sum()) >= config.min_visible_keypoints
        }
        if len(usable) < min_frames:
            logger.info("track %d of clip %s has too few usable frames; not fitted", track_id, spec.clip_id)
            continue
        known = np.array(sorted(usable))
        keypoints = np.stack([usable[f] for f in known])
        try:
            result = fit_track(body, camera, keypoints, config)
        except RuntimeError as exc:
            raise StageError("fit", spec.clip_id, f"track {track_id}: {exc}") from exc
        first, last = int(known[0]), int(known[-1])
        all_frames = np.arange(first, last + 1)
        observed = np.isin(all_frames, known)
        orient = _interpolate(all_frames, known, result.global_orient)
        transl = _interpolate(all_frames, known, result.transl)
        pose = _interpolate(all_frames, known, result.body_pose)
        errors = np.interp(all_frames, known, result.error_px)
        with torch.no_grad():
            pheno = torch.as_tensor(result.phenotype[None], dtype=body.dtype)
            joints = body(pheno, torch.as_tensor(orient, dtype=body.dtype), torch.as_tensor(transl, dtype=body.dtype), torch.as_tensor(pose, dtype=body.dtype))["keypoints"].double().numpy()
        joints[observed] = result.joints3d
        subject_id = subject_pseudonym(spec.secret, spec.clip_id, track_id)
        for i, f in enumerate(all_frames):
            records.append(
                FitFrame(
                    track_id=track_id,
                    frame=int(f),
                    global_orient=tuple(orient[i]),
                    transl=tuple(transl[i]),
                    body_pose=pose[i].reshape(-1).tolist(),
                    joints3d=[tuple(p) for p in joints[i]],
                    reprojection_error_px=float(errors[i]),
                    observed=bool(observed[i]),
                )
            )
        tracks.append(
            FitTrack(
                track_id=track_id,
                subject_id=subject_id,
                body_model=body.name,
                pose_bones=list(body.pose_bones),
                phenotype={k: float(v) for k, v in zip(PHENOTYPE_LABELS, result.phenotype)},
                age_years=result.age_years,
                height_m=result.height_m,
                first_frame=first,
                last_frame=last,
                n_frames=len(all_frames),
                mean_reprojection_error_px=float(result.error_px.mean()),
            )
        )
        progress(len(observations))
    records.sort(key=lambda r: (r.frame, r.track_id))
    write_jsonl(folder / FRAMES_FILE, records)
    write_json_atomic(folder / TRACKS_JSON, {"tracks": [t.model_dump(mode="json") for t in tracks]})
    return {
        "tracks": len(tracks),
        "mean_reprojection_error_px": float(np.mean([t.mean_reprojection_error_px for t in tracks])) if tracks else None,
    }


def load_fit(folder: Path):
    """(camera, tracks, frame-record iterator) of a fit output."""
    import json

    from anonymizer.core.records import Camera

    camera = Camera.model_validate_json((folder / CAMERA_FILE).read_text(encoding="utf-8"))
    tracks = [FitTrack.model_validate(t) for t in json.loads((folder / TRACKS_JSON).read_text(encoding="utf-8"))["tracks"]]
    return camera, tracks, read_jsonl(folder / FRAMES_FILE, FitFrame)
