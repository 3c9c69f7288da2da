"""Package stage unit: the release gate, then every admitted subject's shards of one clip.

Output folder (work area, never published as such)::

    gate.json                                 every track's gate decision (steward-only)
    subjects/<subject>/<clip>.{mcap,npz,usdz,bvh,glb}
    parts/<subject>/<clip>.parquet            the session's rows of the frame table
    sessions/<subject>/<clip>.json            SessionDocument
    clips/<clip>/mesh.mp4                     when include_mesh_video: the released tracks alone

The stage reads the roles from the fit output and the audit from the audit output (see
:mod:`anonymizer.package.gate`). Shape, height, age and ``joints3d`` are the released ones of the
run's ``shapes`` input (:mod:`anonymizer.shapes`), never the fitted ones when a
mitigation generalised them; skeleton formats are rigged from the released phenotype too. Each
session is read once, in batches, and fanned out to every writer, so memory stays flat in the
session's length.

No date is recorded here: an output under the run's folder holding the day it was made would
hold a source's date whenever a session is packaged the day it was recorded (the privacy scan
finds it). The release states its publication date (:func:`anonymizer.package.release.publication_date`).
"""

from __future__ import annotations

import itertools
import json
import logging
from contextlib import ExitStack
from pathlib import Path
from typing import Iterable

import numpy as np

from anonymizer.audit.records import ClipAudit
from anonymizer.audit.stage import AuditOutput
from anonymizer.core.artifacts import copy_file, write_json_atomic
from anonymizer.core.errors import StageError
from anonymizer.core.records import KEYPOINT_NAMES, FitTrack
from anonymizer.core.sealing import write_text_sealed
from anonymizer.core.stage import Opener, Stage, StageOutput, Unit
from anonymizer.fit.stage import FitOutput
from anonymizer.ingest.stage import IngestOutput
from anonymizer.package.bvh import SessionBvhWriter
from anonymizer.package.config import PackageConfig
from anonymizer.package.gate import GATE_FILE, GateDecision, decide
from anonymizer.package.gltf import SessionGltfWriter
from anonymizer.package.mcap_shard import SessionMcapWriter
from anonymizer.package.npz import SessionNpzWriter
from anonymizer.package.messages import CameraDocument, SessionDocument, document_json, world_fields
from anonymizer.package.parquet_shard import SessionParquetWriter
from anonymizer.package.release import SESSION_SUFFIXES
from anonymizer.package.rig import SkeletonRig
from anonymizer.package.session import FrameBatch, SessionInfo, fit_batches
from anonymizer.package.usd_shard import SessionUsdWriter
from anonymizer.package.world import world_frame
from anonymizer.shapes.mitigation import released_frames, released_track
from anonymizer.render.stage import RenderOutput
from anonymizer.shapes.stage import ShapesOutput
from anonymizer.track.stage import TrackOutput

logger = logging.getLogger(__name__)

SUBJECTS_DIR = "subjects"
PARTS_DIR = "parts"
SESSIONS_DIR = "sessions"
CLIPS_DIR = "clips"


class PackageOutput(StageOutput):
    """One clip's packaged sessions (``subjects/``, ``parts/``, ``sessions/``, ``clips/``, see
    :mod:`anonymizer.package.assemble`) and ``gate.json``, the release gate's decision on every track."""

    stage = "package"

    def decisions(self) -> list[GateDecision]:
        return [GateDecision.model_validate(d) for d in json.loads((self.folder / GATE_FILE).read_text(encoding="utf-8"))["decisions"]]

    @staticmethod
    def write_gate(folder: Path, decisions: list[GateDecision]) -> None:
        write_json_atomic(Path(folder) / GATE_FILE, {"decisions": [d.model_dump(mode="json") for d in decisions]})


SKELETON_FORMATS = ("usd", "bvh", "gltf")  # the formats posed with a rig



def formats(config: PackageConfig) -> list[str]:
    """The per-session file formats the config asks for, MCAP and the AMASS-like .npz always."""
    return ["mcap", "npz"] + [f for f in SKELETON_FORMATS if getattr(config, f)]


def needs_rig(config: PackageConfig) -> bool:
    return any(getattr(config, f) for f in SKELETON_FORMATS)


def wants_rig(config: PackageConfig) -> bool:
    """The stage builds each subject's rig: for the skeleton formats, or the MCAP scene's mesh."""
    return needs_rig(config) or config.mcap_mesh


def write_session(
    info: SessionInfo,
    batches: Iterable[FrameBatch],
    folder: Path,
    config: PackageConfig,
    rig: SkeletonRig | None,
) -> SessionDocument:
    """Write one session's files under ``folder`` (the stage layout) from one pass over its batches."""
    wanted = formats(config)
    if rig is None and needs_rig(config):
        raise StageError("package", info.session_id, "skeleton formats need the body model's rig")
    names = {fmt: f"{info.session_id}{SESSION_SUFFIXES[fmt]}" for fmt in wanted}
    subject_dir = folder / SUBJECTS_DIR / info.subject_id
    writer_types = {"mcap": SessionMcapWriter, "npz": SessionNpzWriter, "usd": SessionUsdWriter, "bvh": SessionBvhWriter, "gltf": SessionGltfWriter}
    observed = detected = 0
    with ExitStack() as stack:
        writers = [stack.enter_context(SessionParquetWriter(folder / PARTS_DIR / info.subject_id / f"{info.session_id}.parquet", info))]
        for fmt in wanted:
            args = (subject_dir / names[fmt], info, rig) if fmt in SKELETON_FORMATS else (subject_dir / names[fmt], info)
            if fmt == "mcap" and config.mcap_mesh:
                args = (subject_dir / names[fmt], info, rig)  # its mesh, posed per frame, in the Foxglove scene
            writers.append(stack.enter_context(writer_types[fmt](*args)))
        for batch in batches:
            for writer in writers:
                writer.write(batch)
            observed += int(batch.observed.sum())
            detected += int(batch.has_keypoints.sum())
    cam = info.camera
    document = SessionDocument(
        session_id=info.session_id,
        fps=info.fps,
        first_frame=info.first_frame,
        n_frames=info.n_frames,
        observed_frames=observed,
        keypoint_frames=detected,
        phenotype=info.phenotype,
        age_years=info.age_years,
        height_m=info.height_m,
        height_sd_m=info.height_sd_m,
        camera=CameraDocument(fx=cam.fx, fy=cam.fy, cx=cam.cx, cy=cam.cy, width=cam.width, height=cam.height),
        files=names,
        **world_fields(info.world),
    )
    target = folder / SESSIONS_DIR / info.subject_id / f"{info.session_id}.json"
    # Not key-sorted: the phenotype's order is the order of the stored arrays.
    write_text_sealed(target, json.dumps(document_json(document), indent=2) + "\n")
    return document


def session_rig(track: FitTrack, config: PackageConfig, spec, bodies: dict[str, object]) -> SkeletonRig:
    """The rig the skeleton formats of ``track`` are written with (``bodies`` caches the models).

    anny's rig is exact and embeds anny's mesh (CC0 assets). SMPL-A's is built from the user's
    SMPL files named by ``[fit] model_path`` / ``kid_template_path``; its mesh, skin and pose
    correctives are derived from the SMPL model, whose licence forbids redistributing it, so
    they are dropped unless ``embed_licensed_mesh`` (the exports then hold skeleton and
    animation only, and meshes are regenerated from the parameters with the user's own files).
    """
    import torch

    if track.body_model == "anny":
        if "anny" not in bodies:
            from anonymizer.body.registry import load_body_model

            bodies["anny"] = load_body_model("anny", dtype=torch.float64)  # the rig is built once, exactly
        return SkeletonRig.from_anny(bodies["anny"], track.phenotype, track.pose_bones)
    if track.body_model == "smpl-a":
        if "smpl-a" not in bodies:
            from anonymizer.body.registry import load_body_model

            fit = spec.pipeline.fit
            paths = {name: getattr(fit, name, None) for name in ("model_path", "kid_template_path")}
            missing = [name for name, value in paths.items() if value is None]
            if missing:
                raise StageError(
                    "package", track.subject_id, f"USD, BVH and glTF of an smpl-a fit need [fit] {' and '.join(missing)} "
                    "(the user's SMPL files), or set usd, bvh and gltf to false under [package]",
                )
            bodies["smpl-a"] = load_body_model("smpl-a", **paths, dtype=torch.float64)
        rig = SkeletonRig.from_smpl(
            bodies["smpl-a"], track.phenotype, track.pose_bones, config.pose_corrective_components
        )
        return rig if config.embed_licensed_mesh else rig.without_mesh()
    raise StageError("package", track.subject_id, f"no skeleton rig for body model {track.body_model!r}")


def write_released_video(
    spec,
    clip,
    camera,
    tracks: list[FitTrack],
    released: set[int],
    shapes: dict,
    target: Path,
    body=None,
) -> None:
    """Write the clip's mesh video as released: the meshes of the ``released`` tracks, nobody else's.

    The render stage's video draws every fitted track, refused ones included, because the audit
    checks them all; it never enters a release as it is. When every track is released, that
    video is exactly this one (same renderer, config, colours and shapes; the encoder is
    deterministic) and is copied. Otherwise the released tracks are rendered again with the same
    renderer, coloured by their order among themselves, so no colour hints at a refused track.
    One video per clip rather than one per subject: the subjects of a clip keep their shared
    scene, and everyone in it is released anyway.
    """
    from anonymizer.fit.body import build_body
    from anonymizer.render.stage import render_mesh_video

    chosen = [t for t in tracks if t.track_id in released]
    if len(chosen) == len(tracks):
        copy_file(spec.input(RenderOutput).video, target)
        return
    target.parent.mkdir(parents=True, exist_ok=True)
    frames = spec.input(FitOutput).frames()
    body = body if body is not None else build_body(spec.pipeline.fit)
    render_mesh_video(target, clip, camera, chosen, frames, shapes, body, spec.pipeline.render)
    logger.info(
        "mesh video of clip %s: %d of %d tracks rendered, the refused ones left out", clip.clip_id, len(chosen), len(tracks)
    )


def _load_audit(spec: Unit) -> ClipAudit | None:
    try:
        return spec.input(AuditOutput).audit()
    except FileNotFoundError:
        return None


def run(spec, folder: Path, progress) -> dict:
    from anonymizer.fit.stage import load_floor
    from anonymizer.render.stage import VIDEO_FILE

    config: PackageConfig = spec.config
    clip = spec.input(IngestOutput).clip()
    fit = spec.input(FitOutput)
    fit_dir = fit.folder
    camera, tracks = fit.camera(), fit.tracks()
    floor = load_floor(fit_dir)  # None: no calibrated camera, no world frame
    roles = fit.roles()
    audit = _load_audit(spec)
    decisions: list[GateDecision] = [
        decide(track, roles.get(track.track_id), audit, set(config.gate_overrides)) for track in tracks
    ]
    PackageOutput.write_gate(folder, decisions)
    for d in decisions:
        if not d.released:
            logger.warning("release gate: subject %s of clip %s refused: %s", d.subject_id, clip.clip_id, "; ".join(d.reasons))
        elif d.waived:
            logger.warning("release gate: subject %s released with %s waived", d.subject_id, ", ".join(c.value for c in d.waived))
    released = {d.track_id for d in decisions if d.released}

    shapes = spec.input(ShapesOutput).for_tracks(spec.stage, spec.clip_id, tracks)
    age_bands = spec.input(ShapesOutput).shapes().mitigation.age_bands_years  # the bands the shapes were generalised by
    rig_bodies: dict[str, object] = {}  # body model name -> the model rigs are built from
    pose_body = None
    sessions = []
    for fitted in tracks:
        if fitted.track_id not in released:
            progress(1)
            continue
        shape = shapes[fitted.track_id]
        track = released_track(fitted, shape)  # what every writer, the rig included, reads
        rig = session_rig(track, config, spec, rig_bodies) if wants_rig(config) else None
        frames = (r for r in fit.frames() if r.track_id == track.track_id)
        if shape.generalised:
            if pose_body is None:
                from anonymizer.fit.body import build_body

                pose_body = build_body(spec.pipeline.fit)  # the very body the render poses the shape with
            frames = released_frames(pose_body, shape, frames)
        world = None
        if floor is not None:
            first = next(frames)
            frames = itertools.chain([first], frames)
            # The root about which global_orient turns: anny's origin, SMPL-A's shaped pelvis.
            offset = (rig or session_rig(track, config, spec, rig_bodies)).root_offset if track.body_model != "anny" else None
            world = world_frame(floor, np.asarray(first.transl), offset)
        info = SessionInfo.from_fit(track, clip.clip_id, clip.fps, camera, KEYPOINT_NAMES, shape, world, age_bands)
        keypoints = (
            (f.frame, p.person)
            for f in spec.input(TrackOutput).frames()
            for p in f.persons
            if p.track_id == track.track_id
        )
        write_session(info, fit_batches(info, frames, keypoints), folder, config, rig)
        sessions.append(track.subject_id)
        progress(1)
    if config.include_mesh_video and sessions:
        write_released_video(spec, clip, camera, tracks, released, shapes, folder / CLIPS_DIR / clip.clip_id / VIDEO_FILE, pose_body)
    return {
        "subjects": sorted(sessions),
        "refused": len(decisions) - len(sessions),
        "waived": {d.subject_id: [c.value for c in d.waived] for d in decisions if d.released and d.waived},
    }


def _fitted_tracks(inputs: Opener) -> int:
    return len(inputs(FitOutput).tracks())


# Progress counts every fitted track, released or refused.
STAGE = Stage(
    name="package", output=PackageOutput,
    reads=(IngestOutput, TrackOutput, FitOutput, ShapesOutput, RenderOutput, AuditOutput),
    progress_unit="tracks", progress_total=_fitted_tracks,
)
