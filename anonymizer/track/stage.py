"""Track stage unit: link one clip's detections into tracks."""

from __future__ import annotations

from pathlib import Path

from anonymizer.core.records import FrameDetections, TrackedFrame, read_jsonl, write_jsonl
from anonymizer.keypoints.stage import DETECTIONS_FILE
from anonymizer.track.hungarian import track_detections, track_lengths

CODE_VERSION = "1"
TRACKS_FILE = "tracks.jsonl"


def run(spec, folder: Path, progress) -> dict:
    detections = read_jsonl(spec.input_dir("keypoints") / DETECTIONS_FILE, FrameDetections)

    def counted():
        for frame in track_detections(detections, spec.config):
            progress(1)
            yield frame

    write_jsonl(folder / TRACKS_FILE, counted())
    lengths = track_lengths(read_jsonl(folder / TRACKS_FILE, TrackedFrame))
    kept = {t: n for t, n in lengths.items() if n >= spec.config.min_track_frames}
    return {
        "tracks": len(kept),
        "track_frames": {str(t): n for t, n in sorted(kept.items())},
        "dropped_fragments": {str(t): n for t, n in sorted(lengths.items()) if t not in kept},
    }
