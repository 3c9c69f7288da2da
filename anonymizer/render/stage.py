"""Render stage unit: the released meshes of one clip as a mesh-only H.264 video.

Frames are drawn from the fitted pose and the *released* shape alone (the run's ``shapes``
input, see :mod:`anonymizer.shapes`: the fitted shape under mitigation ``none``, the
generalised one otherwise, with the translation the package stage releases), at the source's
size, frame rate and camera; no source pixel is ever read here.

The render stage draws every fitted track (the audit checks each of them);
:func:`render_mesh_video` is also what the package stage calls to draw the released tracks alone.
"""

from __future__ import annotations

from itertools import groupby
from pathlib import Path
from typing import Callable, Iterable, Sequence

import numpy as np
import torch

from anonymizer.body.anny_model import AnnyBody
from anonymizer.core.records import FitFrame, FitTrack
from anonymizer.core.stage import Stage, StageOutput, Unit
from anonymizer.fit.body import build_body
from anonymizer.fit.stage import FitOutput
from anonymizer.ingest.stage import IngestOutput, clip_frames
from anonymizer.render.config import RenderConfig
from anonymizer.render.offscreen import MeshRenderer
from anonymizer.render.video import H264Writer
from anonymizer.shapes.mitigation import released_frames
from anonymizer.shapes.records import ReleasedShape
from anonymizer.shapes.stage import ShapesOutput

VIDEO_FILE = "mesh.mp4"
_POSE_BATCH = 32  # frames posed together: a few MB of vertices per track


class RenderOutput(StageOutput):
    """``mesh.mp4``: the mesh-only H.264 video of one clip."""

    stage = "render"

    @property
    def video(self) -> Path:
        return self.folder / VIDEO_FILE


def posed_vertices(body: AnnyBody, phenotype: dict[str, float], records) -> np.ndarray:
    """(N, V, 3) full meshes of a track's FitFrame records, camera frame, metres."""
    pheno = torch.tensor([[phenotype[k] for k in body.shape_labels]], dtype=body.dtype)
    orient = torch.tensor([r.global_orient for r in records], dtype=body.dtype)
    transl = torch.tensor([r.transl for r in records], dtype=body.dtype)
    pose = torch.tensor([r.body_pose for r in records], dtype=body.dtype).reshape(len(records), -1, 3)
    with torch.no_grad():
        verts = body.pose(pheno, orient, transl, pose, vertices=True).vertices
    assert verts is not None
    return verts.numpy()


def mesh_colours(config) -> list[tuple[float, float, float]]:
    """Every colour a mesh video's surfaces may have before shading: each palette colour and its
    region tints (what the audit's pixel-leak check may explain a pixel by)."""
    out = []
    for base in config.palette:
        tinted = region_colours(base, np.array(sorted(config.region_tints)), config.region_tints)
        out.append(tuple(float(c) for c in base))
        out.extend(tuple(float(c) for c in row) for row in tinted)
    return list(dict.fromkeys(out))


def region_colours(base: tuple[float, float, float], regions: np.ndarray, tints: dict[str, float]) -> np.ndarray:
    """(V, 3) per-vertex colours: the track's colour, tinted per body region towards white
    (positive tint) or black (negative)."""
    base_rgb = np.asarray(base, dtype=np.float32)
    out = np.repeat(base_rgb[None], len(regions), axis=0)
    for region, tint in tints.items():
        mask = regions == region
        out[mask] = base_rgb + (1.0 - base_rgb) * tint if tint >= 0 else base_rgb * (1.0 + tint)
    return out


def render_mesh_video(
    path: Path,
    clip,
    camera,
    tracks: Sequence[FitTrack],
    frames: Iterable[FitFrame],
    shapes: dict[int, ReleasedShape],
    body,
    config: RenderConfig,
    progress: Callable[[int], None] = lambda n: None,
) -> int:
    """Render the meshes of ``tracks``, and of no other track, into the H.264 video ``path``.

    Every frame of the clip is written (``clip``: its ClipInfo; a frame without any of these
    tracks is background alone). A track is coloured by its position in ``tracks``, posed with
    its released shape ``shapes[track_id]``; records of tracks not in ``tracks`` are skipped.
    Returns the frames written; ``progress`` is called once per frame.
    """
    faces = body.faces.numpy()
    palette = config.palette
    regions = body.vertex_regions()
    colour = {t.track_id: region_colours(palette[i % len(palette)], regions, config.region_tints) for i, t in enumerate(tracks)}
    phenotype = {t.track_id: shapes[t.track_id].phenotype for t in tracks}
    # Pose each track's records with its released shape (the fit's own records when not
    # generalised), then render frame by frame.
    per_track: dict[int, list] = {}
    for record in frames:
        if record.track_id in colour:
            per_track.setdefault(record.track_id, []).append(record)
    posed = sorted(
        (r for track_id, records in per_track.items() for r in released_frames(body, shapes[track_id], records)),
        key=lambda r: (r.frame, r.track_id),
    )
    by_frame = {f: list(group) for f, group in groupby(posed, key=lambda r: r.frame)}
    with MeshRenderer(camera, config) as renderer, H264Writer(path, clip.width, clip.height, clip.fps, crf=config.crf, preset=config.preset) as writer:
        for start in range(0, clip.n_frames, _POSE_BATCH):
            # Pose a batch of frames per track at once (one skinning call instead of one per
            # frame); each record is posed alone as before, so the vertices are the same.
            batch = [r for index in range(start, min(start + _POSE_BATCH, clip.n_frames)) for r in by_frame.get(index, [])]
            verts = {}
            for track_id in dict.fromkeys(r.track_id for r in batch):
                records = [r for r in batch if r.track_id == track_id]
                for record, v in zip(records, posed_vertices(body, phenotype[track_id], records)):
                    verts[record.frame, track_id] = v
            for index in range(start, min(start + _POSE_BATCH, clip.n_frames)):
                meshes = [(verts[index, r.track_id], faces, colour[r.track_id]) for r in by_frame.get(index, [])]
                writer.write(renderer.render(meshes))
                progress(1)
    return clip.n_frames


def run(spec: Unit, folder: Path, progress) -> dict:
    clip = spec.input(IngestOutput).clip()
    fit = spec.input(FitOutput)
    tracks = fit.tracks()
    shapes = spec.input(ShapesOutput).for_tracks(spec.stage, spec.clip_id, tracks)
    body = build_body(spec.pipeline.fit)
    n_frames = render_mesh_video(RenderOutput(folder).video, clip, fit.camera(), tracks, fit.frames(), shapes, body, spec.config, progress)
    return {"frames": n_frames, "tracks": len(tracks)}


STAGE = Stage(name="render", output=RenderOutput, reads=(IngestOutput, FitOutput, ShapesOutput), progress_total=clip_frames)
