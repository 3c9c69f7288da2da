"""Audit stage unit: mesh-video agreement with the fit and pixel-leak check of one clip's mesh video.

One pass over the mesh video re-detects keypoints on every frame and compares them with the
detections the fit was fitted to (PCK overall and per joint group, joint-angle series per limb):
the agreement of the render with the fit, not accuracy, for no ground truth is involved. It tests every frame's pixels against the render model and
against the source frame of the same index. The source is read only when the runner hands it
over (``spec.source``); its path is never written. Without it the pixel-leak check records that
frames were not compared, and fails.

Cost: the pixel-leak check sees every frame (a leak may be a single frame); it works in a window
around the meshes and remembers each colour's verdict (:mod:`anonymizer.audit.pixels`), with the
same figures as a whole-frame test. The re-detection (the detector run again on the mesh video,
most of the audit's time) runs on every ``redetect_every``-th frame (:func:`redetect_stride`):
PCK and the per-joint-group shares over frames 0, n, 2n, ... estimate those over every frame
without bias (a fit and its render change little between neighbouring frames), and the clip
audit records the stride (``ClipAudit.redetect_every``), so a reader sees what was compared.
A clip keeps at least ``redetect_min_frames`` compared frames, so a short clip (the demo's) is
re-detected on every frame and its joint-angle correlations rest on enough points.
"""

from __future__ import annotations

from contextlib import closing

import json
import logging
from itertools import zip_longest
from pathlib import Path
from typing import Iterator

import av
import numpy as np

from anonymizer.audit.fidelity import (
    LIMB_ANGLES,
    angle_correlation,
    group_hits,
    keypoint_hits,
    limb_angles,
    match_redetection,
)
from anonymizer.audit.pixels import PixelLeakCheck
from anonymizer.audit.records import ClipAudit, TrackAudit
from anonymizer.core.artifacts import write_json_atomic
from anonymizer.core.errors import AnonymizerError
from anonymizer.core.stage import Stage, StageOutput, Unit
from anonymizer.fit.stage import FitOutput
from anonymizer.ingest.stage import IngestOutput, clip_frames
from anonymizer.detect.registry import create_detector
from anonymizer.render.stage import RenderOutput, mesh_colours
from anonymizer.render.video import read_video_frames
from anonymizer.track.stage import TrackOutput

logger = logging.getLogger(__name__)

AUDIT_FILE = "audit.json"
_THRESHOLDS = (0.05, 0.1)


class AuditOutput(StageOutput):
    """``audit.json``: the :class:`ClipAudit` of one clip."""

    stage = "audit"

    def audit(self) -> ClipAudit:
        return ClipAudit.model_validate(json.loads((self.folder / AUDIT_FILE).read_text(encoding="utf-8")))

    @staticmethod
    def write(folder: Path, audit: ClipAudit) -> None:
        write_json_atomic(Path(folder) / AUDIT_FILE, audit)


def stream_summary(path: Path) -> tuple[int, str]:
    """(number of audio streams, codec of the first video stream) of a video file."""
    with av.open(str(path)) as container:
        audio = len(container.streams.audio)
        codec = container.streams.video[0].codec_context.name if container.streams.video else "none"
    return audio, codec


def source_frames(source: Path, ingest_config) -> Iterator[np.ndarray]:
    """The source's frames as ingest decodes them (RGB uint8, upright)."""
    from anonymizer.ingest.source import iter_frames, probe_source

    probe = probe_source(source, ingest_config)
    for _, frame in iter_frames(source, probe, ingest_config):
        yield frame


def background_rgb8(render_config) -> np.ndarray:
    """(3,) uint8 background the renderer sets (it rounds the configured colour the same way)."""
    return np.round(np.asarray(render_config.background_rgb) * 255.0).astype(np.uint8)


class _TrackTally:
    def __init__(self) -> None:
        self.frames = 0
        self.found = 0
        self.counted = 0
        self.hits = [0, 0]
        self.groups: dict[str, list[int]] = {}
        self.angles_original: dict[str, list[float]] = {name: [] for name in LIMB_ANGLES}
        self.angles_redetected: dict[str, list[float]] = {name: [] for name in LIMB_ANGLES}


def redetect_stride(n_frames: int, config) -> int:
    """Every how many frames the mesh video is re-detected: ``config.redetect_every``, or less
    where the clip would then get fewer than ``config.redetect_min_frames`` compared frames."""
    return max(1, min(config.redetect_every, n_frames // max(config.redetect_min_frames, 1)))


def run(spec: Unit, folder: Path, progress) -> dict:
    config = spec.config
    pipeline = spec.pipeline
    clip = spec.input(IngestOutput).clip()
    tracks = spec.input(FitOutput).tracks()
    fitted = {t.track_id: t for t in tracks}
    video = spec.input(RenderOutput).video
    originals = spec.input(TrackOutput).frames()
    tally = {t: _TrackTally() for t in fitted}
    pixels = PixelLeakCheck(background_rgb8(pipeline.render), mesh_colours(pipeline.render), config.pixel_leak)
    sources: Iterator[np.ndarray | None]
    if spec.source is not None:
        sources = source_frames(spec.source, pipeline.ingest)
    else:
        logger.warning("audit of clip %s: no source given; the pixel-leak check cannot compare frames", spec.clip_id)
        sources = iter(())
    stride = redetect_stride(clip.n_frames, config)
    # The pipeline's own detector re-detects: it sees every person the original stage could.
    with closing(create_detector(pipeline.keypoints)) as detector:
        renders = read_video_frames(video)
        for index, (frame_rgb, original, source) in enumerate(zip_longest(renders, originals, sources)):
            if frame_rgb is None:
                raise AnonymizerError(f"audit of clip {spec.clip_id}: the mesh video has fewer frames than the clip")
            pixels.add(frame_rgb, source)
            if original is None or index % stride:
                progress(1)
                continue
            candidates = detector.detect(frame_rgb)
            for tracked in original.persons:
                if tracked.track_id not in fitted:
                    continue
                t = tally[tracked.track_id]
                match = match_redetection(tracked.person, candidates)
                n, h = keypoint_hits(tracked.person, match, _THRESHOLDS, config.min_keypoint_confidence, config.body_keypoints_only)
                t.frames += 1
                t.found += match is not None
                t.counted += n
                t.hits[0] += h[0]
                t.hits[1] += h[1]
                for group, (counted, hit) in group_hits(tracked.person, match, 0.1, config.min_keypoint_confidence).items():
                    slot = t.groups.setdefault(group, [0, 0])
                    slot[0] += counted
                    slot[1] += hit
                before = limb_angles(tracked.person, config.min_keypoint_confidence)
                after = limb_angles(match, config.min_keypoint_confidence)
                for name in LIMB_ANGLES:
                    t.angles_original[name].append(before[name])
                    t.angles_redetected[name].append(after[name])
            progress(1)
    audits = []
    for track_id, track in fitted.items():
        t = tally[track_id]
        total = max(t.counted, 1)
        pck010 = t.hits[1] / total
        correlations = {
            name: angle_correlation(np.array(t.angles_original[name]), np.array(t.angles_redetected[name])) for name in LIMB_ANGLES
        }
        measured = [c for c in correlations.values() if c is not None]
        angles_ok = not measured or float(np.mean(measured)) >= config.gates.min_angle_correlation
        audits.append(
            TrackAudit(
                track_id=track_id,
                subject_id=track.subject_id,
                frames_compared=t.frames,
                redetected_fraction=t.found / max(t.frames, 1),
                pck_005=t.hits[0] / total,
                pck_010=pck010,
                pck_010_by_group={g: (hit / counted if counted else None) for g, (counted, hit) in sorted(t.groups.items())},
                angle_correlation=correlations,
                passed=t.counted > 0 and pck010 >= config.min_pck_010 and angles_ok,
            )
        )
    audio, codec = stream_summary(video)
    leak = pixels.result()
    result = ClipAudit(
        clip_id=clip.clip_id,
        frames=clip.n_frames,
        tracks=audits,
        mesh_video_audio_streams=audio,
        mesh_video_codec=codec,
        pixel_leak=leak,
        redetect_every=stride,
        passed=audio == 0 and leak.passed and all(a.passed for a in audits),
    )
    AuditOutput.write(folder, result)
    return {"passed": result.passed, "tracks": len(audits), "pixel_leak_passed": leak.passed}


# The pixel-leak check compares every rendered frame with its source frame: the unit reads the source.
STAGE = Stage(
    name="audit", output=AuditOutput, reads=(IngestOutput, TrackOutput, FitOutput, RenderOutput), reads_source=True,
    progress_total=clip_frames,
)

