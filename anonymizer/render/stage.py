"""Render stage unit: the released meshes of one clip as a mesh-only H.264 video.

Frames are drawn from the fitted pose and the *released* shape alone (the run's ``shapes``
input, see :mod:`anonymizer.audit.mitigation`: the fitted shape under mitigation ``none``, the
generalised one otherwise, with the translation the package stage releases), at the source's
size, frame rate and camera; no source pixel is ever read here.
"""

from __future__ import annotations

from itertools import groupby
from pathlib import Path

import numpy as np
import torch

from anonymizer.audit.mitigation import clip_released_shapes, released_frames
from anonymizer.body.anny_model import AnnyBody
from anonymizer.fit.body import build_body
from anonymizer.fit.stage import load_fit
from anonymizer.ingest.stage import load_clip
from anonymizer.render.offscreen import MeshRenderer
from anonymizer.render.video import H264Writer

VIDEO_FILE = "mesh.mp4"


def posed_vertices(body: AnnyBody, phenotype: dict[str, float], records) -> np.ndarray:
    """(N, V, 3) full meshes of a track's FitFrame records, camera frame, metres."""
    pheno = torch.tensor([[phenotype[k] for k in body.shape_labels]], dtype=body.dtype)
    orient = torch.tensor([r.global_orient for r in records], dtype=body.dtype)
    transl = torch.tensor([r.transl for r in records], dtype=body.dtype)
    pose = torch.tensor([r.body_pose for r in records], dtype=body.dtype).reshape(len(records), -1, 3)
    with torch.no_grad():
        return body(pheno, orient, transl, pose, vertices=True)["vertices"].numpy()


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


def run(spec, folder: Path, progress) -> dict:
    clip = load_clip(spec.input_dir("ingest"))
    camera, tracks, frames = load_fit(spec.input_dir("fit"))
    body = build_body(spec.pipeline.fit)
    faces = body.faces.numpy()
    palette = spec.config.palette
    regions = body.vertex_regions()
    colour = {t.track_id: region_colours(palette[i % len(palette)], regions, spec.config.region_tints) for i, t in enumerate(tracks)}
    shapes = clip_released_shapes(spec, "render", tracks)
    phenotype = {t.track_id: shapes[t.track_id].phenotype for t in tracks}
    # Pose each track's records with its released shape (the fit's own records when not
    # generalised), then render frame by frame.
    per_track: dict[int, list] = {}
    for record in frames:
        per_track.setdefault(record.track_id, []).append(record)
    posed = sorted(
        (r for track_id, records in per_track.items() for r in released_frames(body, shapes[track_id], records)),
        key=lambda r: (r.frame, r.track_id),
    )
    by_frame = {f: list(group) for f, group in groupby(posed, key=lambda r: r.frame)}
    with MeshRenderer(camera, spec.config) as renderer, H264Writer(folder / VIDEO_FILE, clip.width, clip.height, clip.fps, crf=spec.config.crf, preset=spec.config.preset) as writer:
        for index in range(clip.n_frames):
            records = by_frame.get(index, [])
            meshes = []
            for record in records:
                verts = posed_vertices(body, phenotype[record.track_id], [record])[0]
                meshes.append((verts, faces, colour[record.track_id]))
            writer.write(renderer.render(meshes))
            progress(1)
    return {"frames": clip.n_frames, "tracks": len(tracks)}
