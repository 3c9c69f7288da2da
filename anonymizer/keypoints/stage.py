"""Keypoints stage unit: 2D keypoints of every person in every frame of one clip.

The detector is the one the config names (:func:`anonymizer.detect.registry.create_detector`),
run on every decoded frame; with ``detector = "import"`` the keypoints are read instead from the
file beside the source (:mod:`anonymizer.detect.importers`) and no frame is decoded.
"""

from __future__ import annotations

from pathlib import Path
from typing import Iterator

from anonymizer.core.errors import InputError
from anonymizer.core.records import ClipInfo, FrameDetections, write_jsonl
from anonymizer.detect.config import DetectorKind, ImportConfig
from anonymizer.detect.importers import read_keypoints
from anonymizer.detect.registry import create_detector
from anonymizer.ingest.source import iter_frames, probe_source
from anonymizer.ingest.stage import load_clip

DETECTIONS_FILE = "detections.jsonl"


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


def run(spec, folder: Path, progress) -> dict:
    clip = load_clip(spec.input_dir("ingest"))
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
    write_jsonl(folder / DETECTIONS_FILE, counted(records))
    if counts["frames"] != clip.n_frames:
        counts["frames_expected"] = clip.n_frames
    return counts
