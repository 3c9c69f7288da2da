"""Ingest stage unit: probe one source and record what the pipeline may know of it."""

from __future__ import annotations

from pathlib import Path

from anonymizer.core.artifacts import write_json_atomic
from anonymizer.core.records import ClipInfo
from anonymizer.core.stage import Opener, Stage, StageOutput, Unit
from anonymizer.ingest.source import probe_source

CLIP_FILE = "clip.json"


class IngestOutput(StageOutput):
    """``clip.json``: the :class:`ClipInfo` of one source."""

    stage = "ingest"

    def clip(self) -> ClipInfo:
        return ClipInfo.model_validate_json((self.folder / CLIP_FILE).read_text(encoding="utf-8"))

    @staticmethod
    def write(folder: Path, clip: ClipInfo) -> None:
        write_json_atomic(Path(folder) / CLIP_FILE, clip)


def clip_frames(inputs: Opener) -> int:
    """The frame count of a unit's clip: the progress total of the stages that count frames."""
    return inputs(IngestOutput).clip().n_frames


def run(spec: Unit, folder: Path, progress) -> dict:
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
    IngestOutput.write(folder, clip)
    progress(1)
    return {"n_frames": clip.n_frames, "source_had_audio": probe.has_audio}


# Probing counts one item per clip; the unit reads the source itself.
STAGE = Stage(name="ingest", output=IngestOutput, reads_source=True, progress_unit="clips")

