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
from typing import Iterable, Iterator

import numpy as np
import torch
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from anonymizer.body.interface import BodyModel
from anonymizer.core.artifacts import write_json_atomic
from anonymizer.core.errors import StageError
from anonymizer.core.pseudonym import roster_subject_pseudonym, subject_pseudonym
from anonymizer.core.records import Camera, FitFrame, FitTrack, Role, TrackRole, read_jsonl, write_jsonl
from anonymizer.core.stage import Opener, Stage, StageOutput, Unit
from anonymizer.fit.aionhmr import TrackFitResult, default_camera, fit_sequence
from anonymizer.fit.body import build_body
from anonymizer.fit.cues import CalibratedCamera, Floor, SubjectPrior
from anonymizer.ingest.stage import IngestOutput
from anonymizer.track.roles import ClipOverrides, Roster, TrackEvidence, assign_roles, merge_tracks
from anonymizer.track.stage import TrackOutput

logger = logging.getLogger(__name__)

TRACKS_JSON = "tracks.json"
FRAMES_FILE = "frames.jsonl"
CAMERA_FILE = "camera.json"
FLOOR_FILE = "floor.json"  # the calibrated floor in the camera frame; the package states a world frame from it
ROLES_FILE = "roles.json"  # read by the release gate through FitOutput.roles
# A roster adult without an age: anny's proportions stop changing at about 18 and the WHO height
# reference at 19, so any adult age between serves; the SD lets the keypoints choose within.
ADULT_PRIOR_YEARS = 35.0
ADULT_PRIOR_SD_YEARS = 15.0



class FitOutput(StageOutput):
    """``camera.json``, ``tracks.json`` (every fitted :class:`FitTrack`), ``frames.jsonl`` (their
    :class:`FitFrame` records by frame, then track) and ``roles.json`` (a role for every track)."""

    stage = "fit"

    def camera(self) -> Camera:
        return Camera.model_validate_json((self.folder / CAMERA_FILE).read_text(encoding="utf-8"))

    def tracks(self) -> list[FitTrack]:
        return [FitTrack.model_validate(t) for t in json.loads((self.folder / TRACKS_JSON).read_text(encoding="utf-8"))["tracks"]]

    def frames(self) -> Iterator[FitFrame]:
        return read_jsonl(self.folder / FRAMES_FILE, FitFrame)

    def roles(self) -> dict[int, TrackRole]:
        """Track id -> role; empty when the output has no ``roles.json`` (every track then counts
        as unassigned, unconfirmed and without consent: the release gate fails closed).

        Raises :class:`StageError` when the file exists but is malformed or lists a track twice.
        """
        path = self.folder / ROLES_FILE
        if not path.is_file():
            logger.warning("no %s in the fit output: every track counts as unassigned", ROLES_FILE)
            return {}
        try:
            roles = [TrackRole.model_validate(r) for r in json.loads(path.read_text(encoding="utf-8"))["roles"]]
        except (OSError, ValueError, KeyError, TypeError, ValidationError) as exc:
            raise StageError(self.stage, ROLES_FILE, f"unreadable roles file ({exc})") from exc
        by_track: dict[int, TrackRole] = {}
        for role in roles:
            if role.track_id in by_track:
                raise StageError(self.stage, ROLES_FILE, f"track {role.track_id} listed twice")
            by_track[role.track_id] = role
        return by_track

    @staticmethod
    def write_camera(folder: Path, camera: Camera) -> None:
        write_json_atomic(Path(folder) / CAMERA_FILE, camera)

    @staticmethod
    def write_tracks(folder: Path, tracks: list[FitTrack]) -> None:
        write_json_atomic(Path(folder) / TRACKS_JSON, {"tracks": [t.model_dump(mode="json") for t in tracks]})

    @staticmethod
    def write_frames(folder: Path, records: Iterable[FitFrame]) -> None:
        """Records sorted by frame, then track, as the fit merges them."""
        write_jsonl(Path(folder) / FRAMES_FILE, records)

    @staticmethod
    def write_roles(folder: Path, roles: Iterable[TrackRole]) -> None:
        write_json_atomic(Path(folder) / ROLES_FILE, {"roles": [r.model_dump(mode="json") for r in roles]})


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


class StewardCues:
    """The per-clip cues of a run from the steward's files: a camera calibration for every
    clip, the roster, and each clip's ``<overrides_dir>/<clip_id>.toml`` when present.

    Called with a clip id. The calibration and roster are read here, once, and only their
    content travels with the work. The cues come from those files alone, never from what a
    stage made, so the runner may ask for them before any stage ran
    (``known_before_stages``): the detector and tracker search harder in a session where the
    steward confirms a child. A steward's own cue function may read the tracker's output, so
    the runner asks it at the fit only.
    """

    known_before_stages = True

    def __init__(self, camera: Path | None = None, roster: Path | None = None, overrides_dir: Path | None = None):
        from anonymizer.fit.cues import load_calibration
        from anonymizer.track.roles import load_roster

        self.calibration = load_calibration(camera) if camera is not None else None
        self.roster = load_roster(roster) if roster is not None else None
        self.overrides_dir = overrides_dir

    def __call__(self, clip_id: str) -> FitCues | None:
        from anonymizer.track.roles import load_clip_overrides

        overrides = load_clip_overrides(self.overrides_dir, clip_id)
        if self.calibration is None and self.roster is None and overrides is None:
            return None
        return FitCues(calibration=self.calibration, roster=self.roster, overrides=overrides)


def make_fit_cues(camera: Path | None = None, roster: Path | None = None, overrides_dir: Path | None = None) -> StewardCues:
    """The cues of a run from the steward's files (:class:`StewardCues`)."""
    return StewardCues(camera, roster, overrides_dir)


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
        if piece.joints_observed is not None:
            values["joints_observed"] = piece.joints_observed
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
                posed = body.pose(
                    pheno,
                    torch.as_tensor(filled["global_orient"][missing], dtype=body.dtype),
                    torch.as_tensor(filled["transl"][missing], dtype=body.dtype),
                    torch.as_tensor(filled["body_pose"][missing], dtype=body.dtype),
                ).keypoints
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
                # An interpolated frame saw none of its points.
                joints_observed=(values["joints_observed"][lookup[int(f)]].tolist() if observed[i] else [False] * joints.shape[1])
                if "joints_observed" in values else None,
            )
        previous = {"frame": frames[-1:], **{k: v[-1:] for k, v in values.items()}}


def _subject_id(spec, cues: FitCues, track_id: int) -> str:
    """A steward-confirmed roster subject keeps one pseudonym across clips; any other track gets
    one of its own."""
    label = cues.label_for(track_id)
    if label is not None:
        return roster_subject_pseudonym(spec.secret, label)
    return subject_pseudonym(spec.secret, spec.clip_id, track_id)


def run(spec: Unit, folder: Path, progress) -> dict:
    config = spec.config
    clip = spec.input(IngestOutput).clip()
    cues = spec.cues if isinstance(spec.cues, FitCues) else FitCues()
    if cues.calibration is not None:
        camera = cues.calibration.camera(clip.width, clip.height)
        floor = cues.calibration.floor_in_camera()
    else:
        camera = default_camera(clip.width, clip.height, config)
        floor = None
    FitOutput.write_camera(folder, camera)
    if floor is not None:
        save_floor(folder, floor)
    # A still image (or a clip shorter than a track's minimum) is fitted frame by frame.
    min_frames = min(spec.pipeline.track.min_track_frames, clip.n_frames)

    per_track: dict[int, dict[int, np.ndarray]] = {}
    for frame in spec.input(TrackOutput).frames():
        for tracked in frame.persons:
            per_track.setdefault(tracked.track_id, {})[frame.frame] = np.asarray(tracked.person.keypoints)
    overrides_file = Path(f"override file of clip {spec.clip_id}")
    tracked = len(per_track)
    per_track = merge_tracks(per_track, cues.overrides, overrides_file=overrides_file)
    dropped = cues.overrides.dropped() if cues.overrides else set()
    # Why each unfitted track was left out, for the run's per-input line.
    left_out = {"steward_merged": tracked - len(per_track), "steward_dropped": 0, "too_short": 0, "too_few_keypoints": 0}

    body = build_body(config)
    estimator = load_estimator(config)
    tracks: list[FitTrack] = []
    part_files: list[Path] = []
    for track_id in sorted(per_track):
        observations = per_track[track_id]
        # Progress counts every tracked person-frame, fitted or not, so the bar ends at its total.
        if track_id in dropped:
            left_out["steward_dropped"] += 1
            progress(len(observations))
            continue
        if len(observations) < min_frames:
            left_out["too_short"] += 1
            progress(len(observations))
            continue
        usable = {
            f: kp for f, kp in sorted(observations.items())
            if int((kp[:, 2] >= config.min_keypoint_confidence).sum()) >= config.min_visible_keypoints
        }
        if len(usable) < min_frames:
            logger.info("track %d of clip %s has too few usable frames; not fitted", track_id, spec.clip_id)
            left_out["too_few_keypoints"] += 1
            progress(len(observations))
            continue
        progress(len(observations) - len(usable))
        part = folder / f".track-{track_id}.jsonl"
        tracks.append(_fit_track(spec, body, camera, floor, estimator, cues, track_id, usable, part, progress))
        part_files.append(part)
    _merge_by_frame(part_files, folder / FRAMES_FILE)
    FitOutput.write_tracks(folder, tracks)
    # Every track of the clip ends in a role, fitted or not; the labels stay in memory.
    fitted = {t.track_id: t for t in tracks}
    evidence = [
        TrackEvidence(
            track_id=track_id,
            subject_id=fitted[track_id].subject_id if track_id in fitted else _subject_id(spec, cues, track_id),
            apparent_age_years=fitted[track_id].age_years if track_id in fitted else None,
            height_m=fitted[track_id].height_m if track_id in fitted else None,
            adult_probability=fitted[track_id].adult_probability if track_id in fitted else None,
        )
        for track_id in sorted(per_track)
    ]
    decisions = assign_roles(evidence, spec.pipeline.track.roles, cues.roster, cues.overrides, overrides_file=overrides_file)
    FitOutput.write_roles(folder, [d.role for d in decisions])
    return {
        "tracks": len(tracks),
        "tracks_left_out": {reason: n for reason, n in left_out.items() if n},
        "mean_reprojection_error_px": float(np.mean([t.mean_reprojection_error_px for t in tracks])) if tracks else None,
    }


def _fit_track(
    spec: Unit, body: BodyModel, camera: Camera, floor: Floor | None, estimator, cues: FitCues, track_id: int,
    usable: dict[int, np.ndarray], part: Path, progress,
) -> FitTrack:
    """Fit one track's usable frames (frame -> (23, 3) keypoints) and write its records to
    ``part``; returns its :class:`FitTrack` (its adult probability the estimator's, None without
    one)."""
    config = spec.config
    known = np.array(sorted(usable))
    keypoints = np.stack([usable[f] for f in known])
    count, last_piece = 0, None
    estimate = estimator.estimate(keypoints) if estimator is not None else None
    if estimate is not None:
        logger.info(
            "track %d of clip %s: estimated %.2f +- %.2f m, %.1f +- %.1f years",
            track_id, spec.clip_id, estimate.height_m, estimate.height_sd_m, estimate.age_years, estimate.age_sd_years,
        )  # fmt: skip
    try:
        # The fit counts its own frames as its L-BFGS stages finish, so a long window moves the bar.
        pieces = fit_sequence(
            body, camera, keypoints, config, prior=cues.prior_for(track_id), floor=floor, estimate=estimate, progress=progress,
        )  # fmt: skip

        def tracked_pieces():
            nonlocal last_piece
            for piece in pieces:
                last_piece = piece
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
    return FitTrack(
        track_id=track_id,
        subject_id=_subject_id(spec, cues, track_id),
        body_model=body.name,
        pose_bones=list(body.pose_bones),
        phenotype={k: float(v) for k, v in zip(body.shape_labels, last_piece.phenotype)},
        age_years=last_piece.age_years,
        age_sd_years=last_piece.age_sd_years,
        adult_probability=estimate.adult_probability if estimate is not None else None,
        height_m=last_piece.height_m,
        height_sd_m=last_piece.height_sd_m,
        scale_cues=[c.value for c in last_piece.cues],
        focal_scale=last_piece.focal_scale,
        first_frame=int(known[0]),
        last_frame=int(known[-1]),
        n_frames=count,
        mean_reprojection_error_px=float(np.mean(errors)),
    )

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


def save_floor(folder: Path, floor: Floor) -> None:
    """Keep the calibrated floor beside the fit: the package stage states a world frame from it."""
    write_json_atomic(folder / FLOOR_FILE, {"normal": np.asarray(floor.normal, dtype=np.float64).tolist(), "offset": float(floor.offset)})


def load_floor(folder: Path) -> Floor | None:
    """The calibrated floor of a fit output (camera frame), or None when the clip had no
    calibrated camera."""
    path = folder / FLOOR_FILE
    if not path.exists():
        return None
    payload = json.loads(path.read_text(encoding="utf-8"))
    return Floor(np.asarray(payload["normal"], dtype=np.float64), float(payload["offset"]))


def load_fit(folder: Path):
    """(camera, tracks, frame-record iterator) of a fit output."""
    output = FitOutput(folder)
    return output.camera(), output.tracks(), output.frames()


def _person_frames(inputs: Opener) -> int:
    return inputs(TrackOutput).person_frames()


# Progress counts every tracked person in every frame; the secret keys the subject pseudonyms,
# and the cues (calibration, roster, overrides) are what the run knows of the clip beyond pixels.
STAGE = Stage(
    name="fit", output=FitOutput, reads=(IngestOutput, TrackOutput), needs_secret=True, takes_cues=True,
    progress_unit="person-frames", progress_total=_person_frames,
)
