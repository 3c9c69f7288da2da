"""A look at one released session before loading it: its mesh rendered from the shards alone.

The mesh is regenerated from the Parquet parameters with the release's body model
(:meth:`anonymizer.release.Session.vertices`) and drawn by the renderer of the mesh videos, in
the session's camera. ``.png`` gives a contact sheet of a few frames spread over the session,
``.mp4`` the whole session (H.264, no audio). Nothing of the source is needed or read.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from anonymizer.release.errors import ReleaseError

logger = logging.getLogger(__name__)
PREVIEW_SUFFIXES = (".png", ".mp4")
_RGB = (0.55, 0.7, 0.95)


def _renderer(session, scale: float):
    from anonymizer.core.records import Camera
    from anonymizer.render.offscreen import MeshRenderer

    cam = session.camera
    size = (max(16, round(cam.width * scale)), max(16, round(cam.height * scale)))
    scaled = Camera(fx=cam.fx * scale, fy=cam.fy * scale, cx=cam.cx * scale, cy=cam.cy * scale, width=size[0], height=size[1])
    return MeshRenderer(scaled)


def preview_frames(session, count: int) -> np.ndarray:
    """The positions in the session of ``count`` frames spread evenly over it, first and last included."""
    return np.unique(np.linspace(0, session.n_frames - 1, max(1, min(count, session.n_frames))).round().astype(int))


def render_preview(session, out: str | Path, *, frames: int = 4, scale: float = 0.5, model_path=None, kid_template_path=None) -> Path:
    """Write a preview of ``session`` (an :class:`anonymizer.release.Session`) to ``out``.

    ``.png``: ``frames`` frames side by side; ``.mp4``: every frame. ``scale`` sizes the image
    against the session's camera. Returns ``out``.
    """
    out = Path(out)
    if out.suffix not in PREVIEW_SUFFIXES:
        raise ReleaseError(f"a preview is {' or '.join(PREVIEW_SUFFIXES)}, not {out.suffix or 'no suffix'}", str(out))
    out.parent.mkdir(parents=True, exist_ok=True)
    faces = session.faces
    files = {"model_path": model_path, "kid_template_path": kid_template_path}
    with _renderer(session, scale) as renderer:
        if out.suffix == ".png":
            from PIL import Image

            chosen = preview_frames(session, frames)
            vertices = session.vertices(chosen, **files)
            tiles = [renderer.render([(v, faces, _RGB)]) for v in vertices]
            Image.fromarray(np.concatenate(tiles, axis=1)).save(out, format="PNG")
        else:
            from anonymizer.render.video import H264Writer

            height, width = renderer.render([]).shape[:2]
            with H264Writer(out, width, height, session.fps) as writer:
                for start in range(0, session.n_frames, 64):
                    for v in session.vertices(slice(start, start + 64), **files):
                        writer.write(renderer.render([(v, faces, _RGB)]))
    logger.info("preview of session %s written to %s", session.session_id, out)
    return out
