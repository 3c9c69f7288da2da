"""Keypoints stage unit: 2D keypoints of every person in every frame of one clip."""

from __future__ import annotations

from pathlib import Path
from typing import Iterator

from anonymizer.core.records import FrameDetections, write_jsonl
from anonymizer.ingest.source import iter_frames, probe_source
from anonymizer.ingest.stage import load_clip
from anonymizer.keypoints.blazepose import BlazePoseDetector

CODE_VERSION = "1"
DETECTIONS_FILE = "detections.jsonl"


def run(spec, folder: Path, progress) -> dict:
    clip = load_clip(spec.input_dir("ingest"))
    ingest_config = spec.pipeline.ingest
    probe = probe_source(spec.source, ingest_config)
    counts = {"frames": 0, "frames_with_person": 0}

    def detections() -> Iterator[FrameDetections]:
        with BlazePoseDetector(spec.config) as detector:
            for index, frame in iter_frames(spec.source, probe, ingest_config):
                persons = detector.detect(frame)
                counts["frames"] += 1
                counts["frames_with_person"] += bool(persons)
                progress(1)
                yield FrameDetections(frame=index, persons=persons)

    write_jsonl(folder / DETECTIONS_FILE, detections())
    if counts["frames"] != clip.n_frames:
        counts["frames_expected"] = clip.n_frames
    return counts
