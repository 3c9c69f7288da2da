"""Ingest stage unit: probe one source and record what the pipeline may know of it."""

from __future__ import annotations

from pathlib import Path

from anonymizer.core.artifacts import write_json_atomic
from anonymizer.core.records import ClipInfo
from anonymizer.ingest.source import probe_source

CLIP_FILE = "clip.json"


def run(spec, folder: Path, progress) -> dict:
    probe = probe_source(spec.source, spec.config)
    clip = ClipInfo(
        clip_id=spec.clip_id,
        kind=probe.kind,
        fps=probe.fps,
        width=probe.width,
        height=probe.height,
        n_frames=probe.n_frames,
        duration_s=probe.duration_s,
    )
    write_json_atomic(folder / CLIP_FILE, clip)
    progress(1)
    return {"n_frames": clip.n_frames, "source_had_audio": probe.has_audio}


def load_clip(folder: Path) -> ClipInfo:
    return ClipInfo.model_validate_json((folder / CLIP_FILE).read_text(encoding="utf-8"))
