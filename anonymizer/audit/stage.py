"""Audit stage unit: kinematic fidelity of one clip's mesh video and its stream checks."""

from __future__ import annotations

import json
from pathlib import Path

import av

from anonymizer.audit.fidelity import keypoint_hits, match_redetection
from anonymizer.audit.records import ClipAudit, TrackAudit
from anonymizer.core.artifacts import write_json_atomic
from anonymizer.core.records import TrackedFrame, read_jsonl
from anonymizer.fit.stage import load_fit
from anonymizer.ingest.stage import load_clip
from anonymizer.keypoints.blazepose import BlazePoseDetector
from anonymizer.render.stage import VIDEO_FILE
from anonymizer.render.video import read_video_frames
from anonymizer.track.stage import TRACKS_FILE

CODE_VERSION = "1"
AUDIT_FILE = "audit.json"
_THRESHOLDS = (0.05, 0.1)


def stream_summary(path: Path) -> tuple[int, str]:
    """(number of audio streams, codec of the first video stream) of a video file."""
    with av.open(str(path)) as container:
        audio = len(container.streams.audio)
        codec = container.streams.video[0].codec_context.name if container.streams.video else "none"
    return audio, codec


def run(spec, folder: Path, progress) -> dict:
    config = spec.config
    clip = load_clip(spec.input_dir("ingest"))
    _, tracks, _ = load_fit(spec.input_dir("fit"))
    fitted = {t.track_id: t for t in tracks}
    video = spec.input_dir("render") / VIDEO_FILE
    originals = read_jsonl(spec.input_dir("track") / TRACKS_FILE, TrackedFrame)
    counted = {t: 0 for t in fitted}
    hits = {t: [0, 0] for t in fitted}
    frames_seen = {t: 0 for t in fitted}
    found = {t: 0 for t in fitted}
    with BlazePoseDetector(spec.pipeline.keypoints) as detector:
        for frame_rgb, original in zip(read_video_frames(video), originals):
            candidates = detector.detect(frame_rgb)
            for tracked in original.persons:
                if tracked.track_id not in fitted:
                    continue
                match = match_redetection(tracked.person, candidates)
                n, h = keypoint_hits(tracked.person, match, _THRESHOLDS, config.min_keypoint_confidence, config.body_keypoints_only)
                frames_seen[tracked.track_id] += 1
                found[tracked.track_id] += match is not None
                counted[tracked.track_id] += n
                hits[tracked.track_id][0] += h[0]
                hits[tracked.track_id][1] += h[1]
            progress(1)
    audits = []
    for track_id, track in fitted.items():
        total = max(counted[track_id], 1)
        pck010 = hits[track_id][1] / total
        audits.append(
            TrackAudit(
                track_id=track_id,
                subject_id=track.subject_id,
                frames_compared=frames_seen[track_id],
                redetected_fraction=found[track_id] / max(frames_seen[track_id], 1),
                pck_005=hits[track_id][0] / total,
                pck_010=pck010,
                passed=counted[track_id] > 0 and pck010 >= config.min_pck_010,
            )
        )
    audio, codec = stream_summary(video)
    result = ClipAudit(
        clip_id=clip.clip_id,
        frames=clip.n_frames,
        tracks=audits,
        mesh_video_audio_streams=audio,
        mesh_video_codec=codec,
        passed=audio == 0 and all(a.passed for a in audits),
    )
    write_json_atomic(folder / AUDIT_FILE, result)
    return {"passed": result.passed, "tracks": len(audits)}


def load_audit(folder: Path) -> ClipAudit:
    return ClipAudit.model_validate(json.loads((folder / AUDIT_FILE).read_text(encoding="utf-8")))
