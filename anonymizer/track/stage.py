"""Track stage unit: link one clip's detections into tracks.

Writes ``tracks.jsonl`` (one :class:`~anonymizer.core.records.TrackedFrame` per frame, as before,
holding only the observations fit to use: flagged ones are left out for the fit to interpolate
over) and ``track_summary.json`` (a :class:`~anonymizer.track.clip.TrackingSummary`: every track
with its flagged frames, merged fragments and gaps, and the detections no track took).
"""

from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import Iterable, Iterator

from anonymizer.core.artifacts import StageStore, write_json_atomic
from anonymizer.core.hashing import stage_key
from anonymizer.core.records import TrackedFrame, read_jsonl, write_jsonl
from anonymizer.core.stage import Stage, StageOutput, Unit
from anonymizer.ingest.stage import IngestOutput, clip_frames
from anonymizer.keypoints.stage import KeypointsOutput
from anonymizer.track.clip import TrackingSummary, keep_reference_ids, track_clip, tracked_frames

logger = logging.getLogger(__name__)

TRACKS_FILE = "tracks.jsonl"
SUMMARY_FILE = "track_summary.json"


class TrackOutput(StageOutput):
    """``tracks.jsonl`` (one :class:`TrackedFrame` per frame) and ``track_summary.json``."""

    stage = "track"

    def frames(self) -> Iterator[TrackedFrame]:
        return read_jsonl(self.folder / TRACKS_FILE, TrackedFrame)

    def summary(self) -> TrackingSummary:
        return TrackingSummary.model_validate_json((self.folder / SUMMARY_FILE).read_text(encoding="utf-8"))

    def person_frames(self) -> int:
        """Tracked persons summed over the frames (the fit's progress total), without validating each record."""
        with open(self.folder / TRACKS_FILE, encoding="utf-8") as handle:
            return sum(len(json.loads(line).get("persons", ())) for line in handle if line.strip())

    @staticmethod
    def write_frames(folder: Path, frames: Iterable[TrackedFrame]) -> None:
        write_jsonl(Path(folder) / TRACKS_FILE, frames)

    @staticmethod
    def write_summary(folder: Path, summary: TrackingSummary) -> None:
        write_json_atomic(Path(folder) / SUMMARY_FILE, summary)


def earlier_plain_run(spec: Unit) -> TrackOutput | None:
    """This clip's track output with the pipeline's own thresholds, when this unit runs with a
    confirmed child's lower ones (:meth:`~anonymizer.track.config.TrackConfig.for_confirmed_child`)
    and that output was made: the run the steward named tracks from. None otherwise, and where
    this unit's keys are not made the way this function remakes them (then ids follow first
    appearance, as in any run)."""
    pipeline = spec.pipeline
    if spec.config == pipeline.track or "ingest" not in spec.inputs or "keypoints" not in spec.inputs:
        return None
    store = StageStore(spec.store_root)
    keypoints = store.load("keypoints", spec.inputs["keypoints"])
    if keypoints is None:
        return None
    ingest = spec.inputs["ingest"]
    # The keys as the runner makes them (stage, code version, config, the previous stage's key);
    # checked on this unit's own keys before the plain run's are trusted.
    lowered = stage_key("keypoints", keypoints.code_version, pipeline.keypoints.for_confirmed_child(), [ingest])
    if lowered != spec.inputs["keypoints"] or stage_key("track", spec.code_version, spec.config, [lowered]) != spec.key:
        logger.warning("clip %s: unit keys are not made as expected; track ids are this run's own", spec.clip_id)
        return None
    plain = stage_key("track", spec.code_version, pipeline.track, [stage_key("keypoints", keypoints.code_version, pipeline.keypoints, [ingest])])
    return TrackOutput.open(store.path("track", plain)) if store.load("track", plain) is not None else None


def run(spec: Unit, folder: Path, progress) -> dict:
    detections = spec.input(KeypointsOutput)
    result = track_clip(detections.detections(), spec.config)
    earlier = earlier_plain_run(spec)
    if earlier is not None:
        # The steward named tracks by the ids of the run they looked at: a child found earlier
        # with lower thresholds must not take another person's id.
        result = keep_reference_ids(result, detections.detections(), earlier.frames(), [t.track_id for t in earlier.summary().tracks])

    def counted():
        for frame in tracked_frames(detections.detections(), result):
            progress(1)
            yield frame

    TrackOutput.write_frames(folder, counted())
    TrackOutput.write_summary(folder, result.summary)
    summary = result.summary
    kept = [t for t in summary.tracks if not t.is_fragment and t.rejected is None]
    return {
        "tracks": len(kept),
        "track_frames": {str(t.track_id): t.good_frames for t in kept},
        "flagged_frames": {str(t.track_id): len(t.flagged) for t in summary.tracks if t.flagged},
        "dropped_fragments": {str(t.track_id): t.observed_frames for t in summary.tracks if t.is_fragment and t.rejected is None},
        "rejected_tracks": {str(t.track_id): t.rejected.value for t in summary.tracks if t.rejected is not None},
        "untracked_detections": summary.untracked_detections,
    }


STAGE = Stage(name="track", output=TrackOutput, reads=(IngestOutput, KeypointsOutput), progress_total=clip_frames)
