"""Package stage unit: one clip's per-subject shards (MCAP and USD) and its mesh video."""

from __future__ import annotations

import os
import shutil
from pathlib import Path

from anonymizer.body.anny_model import AnnyBody
from anonymizer.core.records import TrackedFrame, read_jsonl
from anonymizer.fit.stage import load_fit
from anonymizer.ingest.stage import load_clip
from anonymizer.package.mcap_shard import write_subject_mcap
from anonymizer.package.usd_shard import write_subject_usd
from anonymizer.render.stage import VIDEO_FILE, posed_vertices
from anonymizer.track.stage import TRACKS_FILE

CODE_VERSION = "1"
_VERTEX_BATCH = 32


def subject_dir(folder: Path, subject_id: str) -> Path:
    return folder / "subjects" / subject_id


def run(spec, folder: Path, progress) -> dict:
    clip = load_clip(spec.input_dir("ingest"))
    fit_dir = spec.input_dir("fit")
    _, tracks, frame_records = load_fit(fit_dir)
    by_track: dict[int, list] = {}
    for record in frame_records:
        by_track.setdefault(record.track_id, []).append(record)
    body = AnnyBody(device=spec.pipeline.fit.device)
    faces = body.faces.numpy()
    subjects = []
    for track in tracks:
        target = subject_dir(folder, track.subject_id)
        target.mkdir(parents=True, exist_ok=True)
        frames = by_track.get(track.track_id, [])
        keypoints = (
            (f.frame, p.person)
            for f in read_jsonl(spec.input_dir("track") / TRACKS_FILE, TrackedFrame)
            for p in f.persons
            if p.track_id == track.track_id
        )
        write_subject_mcap(target / f"{clip.clip_id}.mcap", clip, track, frames, keypoints)
        if spec.config.usd:

            def vertex_frames():
                for start in range(0, len(frames), _VERTEX_BATCH):
                    for verts in posed_vertices(body, track.phenotype, frames[start:start + _VERTEX_BATCH]):
                        yield verts

            write_subject_usd(target / f"{clip.clip_id}.usdc", faces, vertex_frames(), clip.fps, track.subject_id, first_frame=track.first_frame)
        subjects.append(track.subject_id)
        progress(1)
    if spec.config.include_mesh_video:
        clip_dir = folder / "clips" / clip.clip_id
        clip_dir.mkdir(parents=True)
        source = spec.input_dir("render") / VIDEO_FILE
        try:
            os.link(source, clip_dir / VIDEO_FILE)
        except OSError:
            shutil.copyfile(source, clip_dir / VIDEO_FILE)
    return {"subjects": sorted(subjects)}
