"""Fit stage unit: AionHMR-a on every track of one clip.

Each track is fitted with :func:`fit_sequence` (windows for long tracks) and written piece by
piece to its own JSON-lines file; the per-track files are then merged by frame into
``frames.jsonl``, so memory stays flat in clip length.
"""

from __future__ import annotations

import heapq
import json
import logging
from pathlib import Path
from typing import Callable, Iterator

import numpy as np
import torch
from pydantic import BaseModel, ConfigDict, Field

from anonymizer.body.interface import BodyModel
from anonymizer.core.artifacts import write_json_atomic
from anonymizer.core.errors import StageError
from anonymizer.core.pseudonym import roster_subject_pseudonym, subject_pseudonym
from anonymizer.core.records import Camera, FitFrame, FitTrack, Role, TrackedFrame, read_jsonl
from anonymizer.fit.aionhmr import TrackFitResult, default_camera, fit_sequence
from anonymizer.fit.body import build_body
from anonymizer.fit.cues import CalibratedCamera, SubjectPrior
from anonymizer.ingest.stage import load_clip
from anonymizer.track.roles import ClipOverrides, Roster, TrackEvidence, assign_roles
from anonymizer.track.stage import TRACKS_FILE

logger = logging.getLogger(__name__)

TRACKS_JSON = "tracks.json"
FRAMES_FILE = "frames.jsonl"
CAMERA_FILE = "camera.json"
ROLES_FILE = "roles.json"  # read by the release gate (anonymizer.package.gate.ROLES_FILE)
# A roster adult without an age: anny's proportions stop changing at about 18 and the WHO height
# reference at 19, so any adult age between serves; the SD lets the keypoints choose within.
ADULT_PRIOR_YEARS = 35.0
ADULT_PRIOR_SD_YEARS = 15.0


class FitCues(BaseModel):
    """What a run knows of one clip beyond its pixels: scale cues and the steward's roster
    (content, never file names; the roster's labels never reach an output)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    calibration: CalibratedCamera | None = None
    priors: dict[int, SubjectPrior] = Field(default_factory=dict, description="track id -> prior, beyond the roster's")
    roster: Roster | None = None
    overrides: ClipOverrides | None = Field(None, description="the steward's override file of this clip")

    def prior_for(self, track_id: int) -> SubjectPrior | None:
        """The explicit prior of a track, else the roster subject its override names."""
        if track_id in self.priors:
            return self.priors[track_id]
        label = self.label_for(track_id)
        subject = self.roster.get(label) if (label and self.roster) else None
        if subject is None:
            return None
        sex = {"f": "female", "m": "male"}.get(subject.sex or "")
        height = subject.height_cm / 100 if subject.height_cm is not None else None
        if subject.age_months is None and height is None and subject.role == Role.ADULT:
            # An adult of unknown age: adult proportions and the WHO adult height, loosely.
            return SubjectPrior(age_months=ADULT_PRIOR_YEARS * 12, age_sd_years=ADULT_PRIOR_SD_YEARS, sex=sex)
        return SubjectPrior(age_months=subject.age_months, sex=sex, height_m=height)

    def label_for(self, track_id: int) -> str | None:
        """The roster label the override gives a track (private)."""
        for entry in self.overrides.track if self.overrides else []:
            if entry.id == track_id and entry.subject is not None:
                return entry.subject
        return None


def make_fit_cues(
    camera: Path | None = None, roster: Path | None = None, overrides_dir: Path | None = None
) -> Callable[[str], FitCues | None]:
    """The per-clip cues of a run from the steward's files: a camera calibration for every
    clip, the roster, and each clip's ``<overrides_dir>/<clip_id>.toml`` when present. Files are
    read here, once; only their content travels with the work."""
    from anonymizer.fit.cues import load_calibration
    from anonymizer.track.roles import load_clip_overrides, load_roster

    calibration = load_calibration(camera) if camera is not None else None
    roster_data = load_roster(roster) if roster is not None else None

    def cues_for(clip_id: str) -> FitCues | None:
        overrides = load_clip_overrides(overrides_dir, clip_id)
        if calibration is None and roster_data is None and overrides is None:
            return None
        return FitCues(calibration=calibration, roster=roster_data, overrides=overrides)

    return cues_for


def load_estimator(config):
    """The keypoint estimator ``config`` names (shipped or fine-tuned weights), or None."""
    if config.estimator == "none":
        return None
    from anonymizer.estimate.model import KeypointEstimator

    return KeypointEstimator.load(config.estimator_path)


def _interpolate(frames: np.ndarray, known: np.ndarray, values: np.ndarray) -> np.ndarray:
    """Linear interpolation of (T_known, ...) values at ``frames`` (held constant past the ends)."""
    flat = values.reshape(len(known), -1)
    out = np.stack([np.interp(frames, known, flat[:, j]) for j in range(flat.shape[1])], axis=1)
    return out.reshape((len(frames),) + values.shape[1:])


def _records(body: BodyModel, track_id: int, known: np.ndarray, pieces: Iterator[TrackFitResult]) -> Iterator[FitFrame]:
    """FitFrame records of every frame from a track's first to its last usable frame.

    Frames without a usable detection are interpolated between their fitted neighbours and
    marked ``observed=False``; the joints of those frames are posed from the interpolated
    parameters.
    """
    previous: dict[str, np.ndarray] | None = None
    for piece in pieces:
        frames = known[piece.frames]
        values = {"global_orient": piece.global_orient, "transl": piece.transl, "body_pose": piece.body_pose, "error": piece.error_px, "joints": piece.joints3d}
        if previous is not None:
            frames = np.concatenate([previous["frame"], frames])
            values = {k: np.concatenate([previous[k], v]) for k, v in values.items()}
        span = np.arange(int(frames[0]) + (1 if previous is not None else 0), int(frames[-1]) + 1)
        observed = np.isin(span, frames)
        filled = {k: _interpolate(span, frames, values[k]) for k in ("global_orient", "transl", "body_pose", "error")}
        joints = np.zeros((len(span),) + piece.joints3d.shape[1:])
        lookup = {int(f): i for i, f in enumerate(frames)}
        for i, f in enumerate(span):
            if observed[i]:
                joints[i] = values["joints"][lookup[int(f)]]
        missing = ~observed
        if missing.any():
            with torch.no_grad():
                pheno = torch.as_tensor(piece.phenotype[None], dtype=body.dtype)
                posed = body(
                    pheno,
                    torch.as_tensor(filled["global_orient"][missing], dtype=body.dtype),
                    torch.as_tensor(filled["transl"][missing], dtype=body.dtype),
                    torch.as_tensor(filled["body_pose"][missing], dtype=body.dtype),
                )["keypoints"]
            joints[missing] = posed.double().cpu().numpy()
        for i, f in enumerate(span):
            yield FitFrame(
                track_id=track_id,
                frame=int(f),
                global_orient=tuple(filled["global_orient"][i]),
                transl=tuple(filled["transl"][i]),
                body_pose=filled["body_pose"][i].reshape(-1).tolist(),
                joints3d=[tuple(p) for p in joints[i]],
                reprojection_error_px=float(filled["error"][i]),
                observed=bool(observed[i]),
            )
        previous = {"frame": frames[-1:], **{k: v[-1:] for k, v in values.items()}}


def _subject_id(spec, cues: FitCues, track_id: int) -> str:
    """A steward-confirmed roster subject keeps one pseudonym across clips; any other track gets
    one of its own."""
    label = cues.label_for(track_id)
    if label is not None:
        return roster_subject_pseudonym(spec.secret, label)
    return subject_pseudonym(spec.secret, spec.clip_id, track_id)


def run(spec, folder: Path, progress) -> dict:
    config = spec.config
    clip = load_clip(spec.input_dir("ingest"))
    cues: FitCues = spec.extras.get("fit_cues") or FitCues()
    if cues.calibration is not None:
        camera = cues.calibration.camera(clip.width, clip.height)
        floor = cues.calibration.floor_in_camera()
    else:
        camera = default_camera(clip.width, clip.height, config)
        floor = None
    write_json_atomic(folder / CAMERA_FILE, camera)
    # A still image (or a clip shorter than a track's minimum) is fitted frame by frame.
    min_frames = min(spec.pipeline.track.min_track_frames, clip.n_frames)

    per_track: dict[int, dict[int, np.ndarray]] = {}
    for frame in read_jsonl(spec.input_dir("track") / TRACKS_FILE, TrackedFrame):
        for tracked in frame.persons:
            per_track.setdefault(tracked.track_id, {})[frame.frame] = np.asarray(tracked.person.keypoints)

    body = build_body(config)
    estimator = load_estimator(config)
    tracks: list[FitTrack] = []
    adult_probability: dict[int, float] = {}
    part_files: list[Path] = []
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
        part = folder / f".track-{track_id}.jsonl"
        count, last_piece = 0, None
        estimate = estimator.estimate(keypoints) if estimator is not None else None
        if estimate is not None:
            adult_probability[track_id] = estimate.adult_probability
            logger.info(
                "track %d of clip %s: estimated %.2f +- %.2f m, %.1f +- %.1f years",
                track_id, spec.clip_id, estimate.height_m, estimate.height_sd_m, estimate.age_years, estimate.age_sd_years,
            )  # fmt: skip
        try:
            pieces = fit_sequence(body, camera, keypoints, config, prior=cues.prior_for(track_id), floor=floor, estimate=estimate)

            def tracked_pieces():
                nonlocal last_piece
                for piece in pieces:
                    last_piece = piece
                    progress(len(piece.frames))
                    yield piece

            with open(part, "w", encoding="utf-8") as handle:
                errors = []
                for record in _records(body, track_id, known, tracked_pieces()):
                    handle.write(record.model_dump_json() + "\n")
                    count += 1
                    if record.observed:
                        errors.append(record.reprojection_error_px)
        except RuntimeError as exc:
            raise StageError("fit", spec.clip_id, f"track {track_id}: {exc}") from exc
        part_files.append(part)
        tracks.append(
            FitTrack(
                track_id=track_id,
                subject_id=_subject_id(spec, cues, track_id),
                body_model=body.name,
                pose_bones=list(body.pose_bones),
                phenotype={k: float(v) for k, v in zip(body.shape_labels, last_piece.phenotype)},
                age_years=last_piece.age_years,
                age_sd_years=last_piece.age_sd_years,
                adult_probability=adult_probability.get(track_id),
                height_m=last_piece.height_m,
                height_sd_m=last_piece.height_sd_m,
                scale_cues=[c.value for c in last_piece.cues],
                focal_scale=last_piece.focal_scale,
                first_frame=int(known[0]),
                last_frame=int(known[-1]),
                n_frames=count,
                mean_reprojection_error_px=float(np.mean(errors)),
            )
        )
    _merge_by_frame(part_files, folder / FRAMES_FILE)
    write_json_atomic(folder / TRACKS_JSON, {"tracks": [t.model_dump(mode="json") for t in tracks]})
    # Every track of the clip ends in a role, fitted or not; the labels stay in memory.
    fitted = {t.track_id: t for t in tracks}
    evidence = [
        TrackEvidence(
            track_id=track_id,
            subject_id=fitted[track_id].subject_id if track_id in fitted else _subject_id(spec, cues, track_id),
            apparent_age_years=fitted[track_id].age_years if track_id in fitted else None,
            height_m=fitted[track_id].height_m if track_id in fitted else None,
            adult_probability=adult_probability.get(track_id),
        )
        for track_id in sorted(per_track)
    ]
    decisions = assign_roles(evidence, spec.pipeline.track.roles, cues.roster, cues.overrides, overrides_file=Path(f"override file of clip {spec.clip_id}"))
    write_json_atomic(folder / ROLES_FILE, {"roles": [d.role.model_dump(mode="json") for d in decisions]})
    return {
        "tracks": len(tracks),
        "mean_reprojection_error_px": float(np.mean([t.mean_reprojection_error_px for t in tracks])) if tracks else None,
    }


def _merge_by_frame(parts: list[Path], target: Path) -> None:
    """Merge per-track record files (each sorted by frame) into one file sorted by frame, track."""
    handles = [open(p, encoding="utf-8") for p in parts]
    try:
        streams = [((json.loads(line)["frame"], i, line) for line in h) for i, h in enumerate(handles)]
        with open(target, "w", encoding="utf-8") as out:
            for _, _, line in heapq.merge(*streams):
                out.write(line)
    finally:
        for h in handles:
            h.close()
    for p in parts:
        p.unlink()


def load_fit(folder: Path):
    """(camera, tracks, frame-record iterator) of a fit output."""
    camera = Camera.model_validate_json((folder / CAMERA_FILE).read_text(encoding="utf-8"))
    tracks = [FitTrack.model_validate(t) for t in json.loads((folder / TRACKS_JSON).read_text(encoding="utf-8"))["tracks"]]
    return camera, tracks, read_jsonl(folder / FRAMES_FILE, FitFrame)
