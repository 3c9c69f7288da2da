"""An overlay preview of one clip, for the steward: the source with its fitted meshes over it.

``<private-dir>/preview/<clip_id>/`` holds

* ``overlay.mp4``: every source frame, each fitted mesh drawn over it in its track's colour, and
  beside each head the track id, its role (and whether it is confirmed) and its fitted height;
* ``contact-sheet.png``: ``sheet_frames`` of those frames, spread over the clip, on one image;
* ``tracks.json``: the same facts as data (:class:`PreviewTracks`), read by ``anonymizer review``.

It shows source pixels, so it is written under the private folder and nowhere else:
:func:`write_preview` refuses a folder inside the run's output. A preview is written into
``<clip_id>.incomplete/`` and renamed when whole; one whose ``fit_key`` matches is reused.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Callable, Iterable

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from anonymizer.core.artifacts import StageStore, write_json_atomic
from anonymizer.core.pseudonym import ensure_outside
from anonymizer.core.sealing import sealed

logger = logging.getLogger(__name__)

PREVIEW_DIR = "preview"
OVERLAY_FILE = "overlay.mp4"
SHEET_FILE = "contact-sheet.png"
TRACKS_FILE = "tracks.json"
MESH_OPACITY = 0.6  # of a mesh pixel over its source pixel: the child stays recognisable beneath
THUMB_WIDTH = 320  # pixels, of each contact-sheet frame
THUMB_LABEL_PX = 11  # font size of the labels on the contact sheet, whatever the clip's size
SHEET_COLUMNS = 4


class PreviewTrack(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")

    track_id: int
    fitted: bool
    role: str
    basis: str
    confirmed: bool
    consented: bool
    height_m: float | None = None
    height_sd_m: float | None = None
    age_years: float | None = None
    first_frame: int | None = None
    last_frame: int | None = None
    colour_rgb: tuple[int, int, int] | None = Field(None, description="of its mesh in the overlay")

    def label(self) -> str:
        """``track 0: child (proposed) 1.12 m``: the id to name in ``anonymizer review``."""
        state = "confirmed" if self.confirmed else self.basis
        height = f" {self.height_m:.2f} m" if self.height_m is not None else ""
        return f"track {self.track_id}: {self.role} ({state}){height}"


class PreviewTracks(BaseModel):
    """``tracks.json`` of a preview: what the steward looked at (private: it names the source)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    clip_id: str
    source: str
    fit_key: str
    overrides_dir: str | None = Field(None, description="the override folder the run read")
    roster: str | None = Field(None, description="the roster the run read")
    frames: int
    tracks: list[PreviewTrack]


def preview_dir(private_dir: Path, clip_id: str) -> Path:
    return Path(private_dir) / PREVIEW_DIR / clip_id


def load_preview(private_dir: Path, clip_id: str) -> PreviewTracks | None:
    path = preview_dir(private_dir, clip_id) / TRACKS_FILE
    try:
        return PreviewTracks.model_validate_json(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None


def _font(size: int):
    from PIL import ImageFont

    return ImageFont.load_default(size=size)


def _project(point: Iterable[float], camera) -> tuple[float, float] | None:
    x, y, z = point
    if z <= 1e-6:
        return None
    return camera.fx * x / z + camera.cx, camera.fy * y / z + camera.cy


def _label(image, records, labels: dict[int, str], colours: dict[int, tuple[int, int, int]], camera, font, scale: float = 1.0) -> None:
    """Draw each record's label above its head (the highest projected joint); ``scale``: of
    ``image`` against the camera's frame (a thumbnail's)."""
    from PIL import ImageDraw

    draw = ImageDraw.Draw(image)
    for record in records:
        points = [p for p in (_project(j, camera) for j in record.joints3d) if p is not None]
        if not points:
            continue
        x = scale * float(np.mean([p[0] for p in points]))
        y = scale * float(min(p[1] for p in points))
        text = labels[record.track_id]
        left, top, right, bottom = draw.textbbox((0, 0), text, font=font)
        w, h = right - left, bottom - top
        x0 = int(np.clip(x - w / 2, 0, max(image.width - w - 4, 0)))
        y0 = int(np.clip(y - h - 10, 0, max(image.height - h - 4, 0)))
        draw.rectangle((x0, y0, x0 + w + 4, y0 + h + 4), fill=(0, 0, 0))
        draw.text((x0 + 2 - left, y0 + 2 - top), text, fill=colours[record.track_id], font=font)


def _thumbnail(image, records, labels: dict[int, str], colours: dict[int, tuple[int, int, int]], camera, font):
    """``image`` (a composited source frame, unlabelled) at ``THUMB_WIDTH``, its labels drawn
    after the resize so they stay readable (a label drawn at the frame's size and shrunk with it
    was 6 pixels high on a 720p clip's sheet)."""
    scale = THUMB_WIDTH / image.width
    thumb = image.resize((THUMB_WIDTH, max(1, round(image.height * scale))))
    _label(thumb, records, labels, colours, camera, font, scale)
    return thumb


def _contact_sheet(thumbs: list[tuple[int, "object"]], path: Path, font) -> None:
    from PIL import Image, ImageDraw

    if not thumbs:
        thumbs = [(0, Image.new("RGB", (THUMB_WIDTH, THUMB_WIDTH * 9 // 16), (0, 0, 0)))]
    w, h = thumbs[0][1].size
    columns = min(SHEET_COLUMNS, len(thumbs))
    rows = (len(thumbs) + columns - 1) // columns
    sheet = Image.new("RGB", (columns * w, rows * h), (0, 0, 0))
    draw = ImageDraw.Draw(sheet)
    for i, (frame, thumb) in enumerate(thumbs):
        x, y = (i % columns) * w, (i // columns) * h
        sheet.paste(thumb, (x, y))
        caption = f"frame {frame}"
        left, top, right, bottom = draw.textbbox((0, 0), caption, font=font)
        draw.rectangle((x, y + h - (bottom - top) - 6, x + right - left + 6, y + h), fill=(0, 0, 0))
        draw.text((x + 3 - left, y + h - (bottom - top) - 3 - top), caption, fill=(255, 255, 255), font=font)
    sheet.save(path, format="PNG")


def _resolved(path: Path | None) -> str | None:
    return str(Path(path).resolve()) if path else None


def preview_is_current(private_dir: Path, clip_id: str, fit_key: str, *, overrides_dir: Path | None = None, roster: Path | None = None) -> bool:
    """Whether the clip's preview is whole and shows this fit, read with these steward files:
    :func:`write_preview` would reuse it."""
    existing = load_preview(private_dir, clip_id)
    if existing is None or existing.fit_key != fit_key or (existing.overrides_dir, existing.roster) != (_resolved(overrides_dir), _resolved(roster)):
        return False
    final = preview_dir(private_dir, clip_id)
    return (final / OVERLAY_FILE).is_file() and (final / SHEET_FILE).is_file()


def write_preview(
    config,
    store: StageStore,
    keys: dict[str, str],
    clip_id: str,
    source: Path,
    private_dir: Path,
    out_dir: Path,
    *,
    overrides_dir: Path | None = None,
    roster: Path | None = None,
    sheet_frames: int = 12,
    progress: Callable[[int], None] = lambda n: None,
) -> Path:
    """Write (or reuse) the preview of one fitted clip; returns its folder.

    Args:
        config: the run's PipelineConfig (body model, renderer and ingest settings).
        store: the run's stage store; ``keys`` the clip's stage keys (ingest and fit are read).
        source: the clip's source, whose pixels the overlay shows.
        out_dir: the run's output folder, which the preview must stay out of.
        progress: called with 1 after each frame of the overlay is written (not on reuse).
    Raises:
        PrivacyError: ``private_dir`` lies inside ``out_dir``.
    """
    from PIL import Image

    from anonymizer.audit.stage import source_frames
    from anonymizer.fit.body import build_body
    from anonymizer.fit.stage import FitOutput
    from anonymizer.ingest.stage import IngestOutput
    from anonymizer.render.offscreen import MeshRenderer
    from anonymizer.render.stage import posed_vertices
    from anonymizer.render.video import H264Writer

    ensure_outside(private_dir, out_dir)
    final = preview_dir(private_dir, clip_id)
    if preview_is_current(private_dir, clip_id, keys["fit"], overrides_dir=overrides_dir, roster=roster):
        return final
    clip = IngestOutput.open(store.path("ingest", keys["ingest"])).clip()
    fit = FitOutput.open(store.path("fit", keys["fit"]))
    camera, tracks, records, roles = fit.camera(), fit.tracks(), fit.frames(), fit.roles()
    palette = config.render.palette
    fitted = {t.track_id: t for t in tracks}
    colours = {t.track_id: tuple(int(round(255 * c)) for c in palette[i % len(palette)]) for i, t in enumerate(sorted(tracks, key=lambda t: t.track_id))}
    entries = []
    for track_id in sorted(set(roles) | set(fitted)):
        role, track = roles.get(track_id), fitted.get(track_id)
        entries.append(
            PreviewTrack(
                track_id=track_id,
                fitted=track is not None,
                role=role.role.value if role else "unassigned",
                basis=role.basis.value if role else "none",
                confirmed=bool(role and role.confirmed),
                consented=bool(role and role.consented),
                height_m=track.height_m if track else None,
                height_sd_m=track.height_sd_m if track else None,
                age_years=track.age_years if track else None,
                first_frame=track.first_frame if track else None,
                last_frame=track.last_frame if track else None,
                colour_rgb=colours.get(track_id),
            )
        )
    labels = {e.track_id: e.label() for e in entries}

    # Sealed over the previous preview whole (:mod:`anonymizer.core.sealing`); a failure leaves that one.
    with sealed(final, folder=True) as incomplete:
        sample = set(np.unique(np.linspace(0, max(clip.n_frames - 1, 0), min(sheet_frames, max(clip.n_frames, 1))).round().astype(int)).tolist())
        font = _font(max(10, min(clip.width, clip.height) // 30))
        thumb_font = _font(THUMB_LABEL_PX)
        body = build_body(config.fit) if tracks else None
        faces = body.faces.numpy() if body is not None else None
        by_frame: dict[int, list] = {}
        for record in records:
            by_frame.setdefault(record.frame, []).append(record)
        thumbs = []
        with MeshRenderer(camera, config.render) as renderer, H264Writer(incomplete / OVERLAY_FILE, clip.width, clip.height, clip.fps) as writer:
            background = renderer.background_rgb8
            for index, frame in enumerate(source_frames(source, config.ingest)):
                here = by_frame.get(index, [])
                out = np.asarray(frame, dtype=np.uint8).copy()
                if here:
                    meshes = [(posed_vertices(body, fitted[r.track_id].phenotype, [r])[0], faces, np.asarray(colours[r.track_id]) / 255.0) for r in here]
                    drawn = renderer.render(meshes)
                    mask = np.any(drawn != background, axis=-1)
                    out[mask] = np.round((1 - MESH_OPACITY) * out[mask] + MESH_OPACITY * drawn[mask]).astype(np.uint8)
                image = Image.fromarray(out)
                if index in sample:
                    thumbs.append((index, _thumbnail(image, here, labels, colours, camera, thumb_font)))
                _label(image, here, labels, colours, camera, font)
                writer.write(np.asarray(image))
                progress(1)
        _contact_sheet(thumbs, incomplete / SHEET_FILE, _font(12))
        overrides, roster_file = _resolved(overrides_dir), _resolved(roster)
        write_json_atomic(
            incomplete / TRACKS_FILE,
            PreviewTracks(
                clip_id=clip_id, source=str(Path(source).resolve()), fit_key=keys["fit"], overrides_dir=overrides, roster=roster_file,
                frames=clip.n_frames, tracks=entries,
            ),
        )
    logger.debug("preview of clip %s written to %s", clip_id, final)
    return final


def preview_lines(preview: PreviewTracks) -> list[str]:
    """The tracks of a preview, one line each, as the review shows them."""
    return [e.label() + ("" if e.fitted else ", not fitted") for e in preview.tracks]
