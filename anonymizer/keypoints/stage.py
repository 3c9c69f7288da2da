"""Keypoints stage unit: 2D keypoints of every person in every frame of one clip.

The detector is the one the config names (:func:`anonymizer.detect.registry.create_detector`),
run on every decoded frame; with ``detector = "import"`` the keypoints are read instead from the
file beside the source (:mod:`anonymizer.detect.importers`) and no frame is decoded.
"""

from __future__ import annotations

from pathlib import Path
from typing import Iterable, Iterator

from anonymizer.core.errors import InputError
from anonymizer.core.records import ClipInfo, FrameDetections, read_jsonl, write_jsonl
from anonymizer.core.stage import Stage, StageOutput, Unit
from anonymizer.detect.config import DetectorKind, ImportConfig
from anonymizer.detect.importers import read_keypoints
from anonymizer.detect.registry import create_detector
from anonymizer.ingest.source import iter_frames, probe_source
from anonymizer.ingest.stage import IngestOutput, clip_frames

DETECTIONS_FILE = "detections.jsonl"


class KeypointsOutput(StageOutput):
    """``detections.jsonl``: one :class:`FrameDetections` per frame of the clip."""

    stage = "keypoints"

    def detections(self) -> Iterator[FrameDetections]:
        return read_jsonl(self.folder / DETECTIONS_FILE, FrameDetections)

    @staticmethod
    def write(folder: Path, records: Iterable[FrameDetections]) -> None:
        write_jsonl(Path(folder) / DETECTIONS_FILE, records)


def precomputed_path(source: Path, config: ImportConfig) -> Path:
    """The keypoint file (or OpenPose folder) beside ``source``."""
    return source.with_name(source.name + config.suffix)


def imported_detections(source: Path, config: ImportConfig, clip: ClipInfo) -> Iterator[FrameDetections]:
    """One record per frame of the clip from the keypoint file beside ``source``.

    Raises:
        InputError: the file is missing or malformed, or names frames the clip does not have.
    """
    path = precomputed_path(Path(source), config)
    if not path.exists():
        raise InputError(path, f"no precomputed keypoints beside the source (detector 'import', format {config.format})")
    frames = read_keypoints(path, config.format, clip.width, clip.height, config.layout)
    beyond = sorted(f for f in frames if f >= clip.n_frames)
    if beyond:
        raise InputError(path, f"frames {beyond[:5]} are beyond the clip's {clip.n_frames} frames")
    for index in range(clip.n_frames):
        yield FrameDetections(frame=index, persons=frames.get(index, []))


def run(spec: Unit, folder: Path, progress) -> dict:
    clip = spec.input(IngestOutput).clip()
    config = spec.config
    counts = {"frames": 0, "frames_with_person": 0, "persons": 0, "most_persons_in_a_frame": 0}

    def counted(records: Iterator[FrameDetections]) -> Iterator[FrameDetections]:
        for record in records:
            counts["frames"] += 1
            counts["frames_with_person"] += bool(record.persons)
            counts["persons"] += len(record.persons)
            counts["most_persons_in_a_frame"] = max(counts["most_persons_in_a_frame"], len(record.persons))
            progress(1)
            yield record

    def detected() -> Iterator[FrameDetections]:
        ingest_config = spec.pipeline.ingest
        probe = probe_source(spec.source, ingest_config)
        with create_detector(config) as detector:
            for index, frame in iter_frames(spec.source, probe, ingest_config):
                yield FrameDetections(frame=index, persons=detector.detect(frame))

    if config.detector == DetectorKind.IMPORT:
        records = imported_detections(spec.source, config.import_config, clip)
    else:
        records = detected()
    KeypointsOutput.write(folder, counted(records))
    if counts["frames"] != clip.n_frames:
        counts["frames_expected"] = clip.n_frames
    return counts


# The detector decodes the source's frames itself (or reads the keypoint file beside it).
STAGE = Stage(name="keypoints", output=KeypointsOutput, reads=(IngestOutput,), reads_source=True, progress_total=clip_frames)
