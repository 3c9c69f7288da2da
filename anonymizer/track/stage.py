"""Track stage unit: link one clip's detections into tracks.

Writes ``tracks.jsonl`` (one :class:`~anonymizer.core.records.TrackedFrame` per frame, as before,
holding only the observations fit to use: flagged ones are left out for the fit to interpolate
over) and ``track_summary.json`` (a :class:`~anonymizer.track.clip.TrackingSummary`: every track
with its flagged frames, merged fragments and gaps, and the detections no track took).
"""

from __future__ import annotations

from pathlib import Path

from anonymizer.core.artifacts import write_json_atomic
from anonymizer.core.records import FrameDetections, read_jsonl, write_jsonl
from anonymizer.keypoints.stage import DETECTIONS_FILE
from anonymizer.track.clip import TrackingSummary, track_clip, tracked_frames

TRACKS_FILE = "tracks.jsonl"
SUMMARY_FILE = "track_summary.json"


def run(spec, folder: Path, progress) -> dict:
    detections = spec.input_dir("keypoints") / DETECTIONS_FILE
    result = track_clip(read_jsonl(detections, FrameDetections), spec.config)

    def counted():
        for frame in tracked_frames(read_jsonl(detections, FrameDetections), result):
            progress(1)
            yield frame

    write_jsonl(folder / TRACKS_FILE, counted())
    write_json_atomic(folder / SUMMARY_FILE, result.summary)
    summary = result.summary
    kept = [t for t in summary.tracks if not t.is_fragment]
    return {
        "tracks": len(kept),
        "track_frames": {str(t.track_id): t.good_frames for t in kept},
        "flagged_frames": {str(t.track_id): len(t.flagged) for t in summary.tracks if t.flagged},
        "dropped_fragments": {str(t.track_id): t.observed_frames for t in summary.tracks if t.is_fragment},
        "untracked_detections": summary.untracked_detections,
    }


def load_track_summary(folder: Path) -> TrackingSummary:
    return TrackingSummary.model_validate_json((folder / SUMMARY_FILE).read_text(encoding="utf-8"))
