"""Probe a source and stream its frames: a video file, a single image or a folder of images.

:func:`probe_source` learns what a source is (kind, rate, size, frame count, content digest) and
every string that identifies it, which must never reach an output: names, paths, dates, container
and EXIF metadata. :func:`iter_frames` then streams RGB frames one at a time, so memory stays flat
in video length. Every problem with an input becomes one :class:`InputError` sentence.

Videos are decoded with PyAV and turned upright by their display matrix (phones store portrait
video sideways), images by their EXIF orientation, so width and height are those of the frames
:func:`iter_frames` yields.
"""

from __future__ import annotations

import datetime as dt
import logging
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import av
import numpy as np
from PIL import Image, ImageOps, UnidentifiedImageError

from anonymizer.core.errors import InputError
from anonymizer.core.hashing import canonical_json, sha256_bytes, sha256_file
from anonymizer.core.records import SourceKind
from anonymizer.ingest.config import IngestConfig

logger = logging.getLogger(__name__)

VIDEO_SUFFIXES = {".mp4", ".avi", ".mov", ".mkv", ".webm"}
IMAGE_SUFFIXES = {".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".webp"}

# Shorter metadata values ("und", "1", "eng") are generic and would flag innocent output bytes.
_MIN_SENSITIVE_LEN = 4

# Container and stream tags that describe the file format, not the recording. They recur in every
# file the same muxer writes, our own outputs included, so listing them would make every output
# look leaky without protecting anyone.
_FORMAT_TAG_KEYS = frozenset(
    {"major_brand", "minor_version", "compatible_brands", "language", "handler_name", "vendor_id", "duration"}
)
# Muxer and codec signatures of FFmpeg itself (``Lavf62.12.103``), likewise in our own outputs.
_FFMPEG_SIGNATURE = re.compile(r"^Lav[fc]\d")

_DATETIME = re.compile(r"^(\d{4})[-:](\d{2})[-:](\d{2})(?:[T ](\d{2}):(\d{2}):(\d{2}))?")

_EXIF_IFD = 0x8769
_GPS_IFD = 0x8825
_EXIF_ORIENTATION = 0x0112
_EXIF_USER_COMMENT = 0x9286
_EXIF_XP_TAGS = frozenset({0x9C9B, 0x9C9C, 0x9C9D, 0x9C9E, 0x9C9F})  # Windows XPTitle..XPSubject, UTF-16LE
_GPS_COORDINATES = ((0x0002, 0x0001), (0x0004, 0x0003))  # (GPSLatitude, GPSLatitudeRef), (GPSLongitude, ...Ref)
_ORIENTATIONS_SWAPPING_AXES = frozenset({5, 6, 7, 8})


@dataclass(frozen=True)
class SourceProbe:
    """What one source is, before any frame is decoded beyond the first.

    ``width``/``height`` are pixels of the upright frames :func:`iter_frames` yields; ``fps`` is
    frames per second (1.0 for a single image, ``IngestConfig.image_folder_fps`` for a folder);
    ``n_frames`` is the number of frames :func:`iter_frames` yields, after ``max_frames``;
    ``duration_s`` is seconds. ``content_sha256`` depends on the bytes only, never on names.
    ``sensitive_strings`` holds every string that identifies the source; none may reach an output.
    """

    kind: SourceKind
    fps: float
    width: int
    height: int
    n_frames: int
    duration_s: float
    has_audio: bool
    content_sha256: str
    sensitive_strings: frozenset[str]


def probe_source(path: str | Path, config: IngestConfig) -> SourceProbe:
    """Probe a video file, an image file or a folder of images.

    Raises:
        InputError: the path is missing, empty, of an unknown kind, unreadable or corrupt.
    """
    path = Path(path)
    if path.is_dir():
        return _probe_folder(path, config)
    if not path.exists():
        raise InputError(path, "no such file or folder")
    if not path.is_file():
        raise InputError(path, "not a regular file or folder")
    suffix = path.suffix.lower()
    if suffix not in VIDEO_SUFFIXES and suffix not in IMAGE_SUFFIXES:
        raise InputError(path, f"not a video or image this tool reads (suffix {suffix or '(none)'})")
    _require_nonempty(path)
    if suffix in VIDEO_SUFFIXES:
        return _probe_video(path, config)
    return _probe_image(path)


def iter_frames(
    path: str | Path, probe: SourceProbe, config: IngestConfig
) -> Iterator[tuple[int, np.ndarray]]:
    """Yield ``(index, frame)`` for the first ``probe.n_frames`` frames, one at a time.

    ``index`` is 0-based; ``frame`` is RGB uint8, shape (probe.height, probe.width, 3).
    ``config`` is the one given to :func:`probe_source`, whose ``max_frames`` ``probe.n_frames``
    already holds.

    Raises:
        InputError: the source yields fewer frames than probed, or a frame cannot be decoded.
    """
    path = Path(path)
    if probe.kind is SourceKind.VIDEO:
        yield from _iter_video(path, probe)
    elif probe.kind is SourceKind.IMAGE:
        yield 0, _check_size(path, _load_image(path), probe)
    else:
        images = _folder_images(path)
        if len(images) < probe.n_frames:
            raise InputError(path, f"the folder changed since it was probed: {len(images)} images, probed {probe.n_frames}")
        for index, image_path in enumerate(images[: probe.n_frames]):
            yield index, _check_size(image_path, _load_image(image_path), probe)


# --- videos ---------------------------------------------------------------------------------


def _probe_video(path: Path, config: IngestConfig) -> SourceProbe:
    sensitive = _path_strings(path) | _mtime_strings(path)
    with _open_video(path) as container:
        stream = _video_stream(path, container)
        has_audio = len(container.streams.audio) > 0
        for key, value in container.metadata.items():
            _add_tag(sensitive, key, value)
        for other in container.streams:
            for key, value in other.metadata.items():
                _add_tag(sensitive, key, value)

        rate = stream.average_rate or stream.guessed_rate or stream.base_rate
        fps = float(rate) if rate else 0.0
        if not fps > 0:
            raise InputError(path, "not a readable video: it has no frame rate")

        total = int(stream.frames or 0)
        try:
            # Decoding the first frame proves the codec works and gives the upright size.
            first = next(container.decode(stream), None)
            if total <= 0:
                total = _count_packets(path, config.max_frames)
        except (av.error.FFmpegError, OSError) as exc:
            raise InputError(path, f"truncated or corrupt video: {_reason(exc)}") from exc
        if first is None:
            raise InputError(path, f"truncated or corrupt video: decoded 0 of {total} frames")
        height, width = _upright(first).shape[:2]

        n_frames = total if config.max_frames is None else min(total, config.max_frames)
        if config.max_frames is not None and n_frames >= config.max_frames:
            # Capped (and a packet count may have stopped at the cap): the duration read.
            duration_s = n_frames / fps
        elif stream.duration is not None and stream.time_base is not None:
            duration_s = float(stream.duration * stream.time_base)
        elif container.duration is not None:
            duration_s = container.duration / av.time_base
        else:
            duration_s = n_frames / fps
    return SourceProbe(
        kind=SourceKind.VIDEO,
        fps=fps,
        width=width,
        height=height,
        n_frames=n_frames,
        duration_s=duration_s,
        has_audio=has_audio,
        content_sha256=_sha256(path),
        sensitive_strings=frozenset(sensitive),
    )


def _open_video(path: Path):
    try:
        return av.open(str(path), mode="r")
    except (av.error.FFmpegError, OSError) as exc:
        hint = ""
        if isinstance(exc, av.error.InvalidDataError) and _starts_like_mp4(path):
            hint = " (it starts like an mp4 but its index, the moov atom, is missing: truncated?)"
        raise InputError(path, f"not a readable video: {_reason(exc)}{hint}") from exc


def _starts_like_mp4(path: Path) -> bool:
    """Whether the file opens with an ISO media ``ftyp`` box, as mp4 and mov files do."""
    try:
        with open(path, "rb") as handle:
            return handle.read(8)[4:8] == b"ftyp"
    except OSError:
        return False


def _video_stream(path: Path, container):
    if container.streams.video:
        return container.streams.video[0]
    if container.streams.audio:
        raise InputError(path, "not a readable video: it has no video stream (audio only)")
    raise InputError(path, "not a readable video: it has no video stream (the file may be truncated or corrupt)")


def _count_packets(path: Path, limit: int | None) -> int:
    """Frames of a video whose container does not record them (mkv, webm), by demuxing only.

    A fresh container is read rather than seeking back, since not every format seeks reliably.
    """
    count = 0
    with _open_video(path) as container:
        for packet in container.demux(_video_stream(path, container)):
            if packet.size:
                count += 1
                if limit is not None and count >= limit:
                    break
    return count


def _iter_video(path: Path, probe: SourceProbe) -> Iterator[tuple[int, np.ndarray]]:
    decoded = 0
    with _open_video(path) as container:
        stream = _video_stream(path, container)
        stream.thread_type = "AUTO"
        try:
            for frame in container.decode(stream):
                if decoded >= probe.n_frames:
                    break
                rgb = _upright(frame)
                if rgb.shape != (probe.height, probe.width, 3):
                    raise InputError(
                        path,
                        f"frame {decoded} is {rgb.shape[1]}x{rgb.shape[0]} but the video is "
                        f"{probe.width}x{probe.height}",
                    )
                yield decoded, rgb
                decoded += 1
        except (av.error.FFmpegError, OSError) as exc:
            raise InputError(
                path, f"truncated or corrupt video: decoded {decoded} of {probe.n_frames} frames ({_reason(exc)})"
            ) from exc
    if decoded < probe.n_frames:
        raise InputError(path, f"truncated or corrupt video: decoded {decoded} of {probe.n_frames} frames")


def _upright(frame) -> np.ndarray:
    """(H, W, 3) uint8 RGB of a decoded frame, rotated as its display matrix says."""
    rgb = frame.to_ndarray(format="rgb24")
    quarter_turns = round((frame.rotation or 0) / 90) % 4
    if quarter_turns:
        # The display matrix rotates counterclockwise; np.rot90 does too.
        rgb = np.ascontiguousarray(np.rot90(rgb, quarter_turns))
    return rgb


# --- images ---------------------------------------------------------------------------------


def _probe_image(path: Path) -> SourceProbe:
    # A single image is loaded whole here: it is one frame, and a corrupt one fails now.
    rgb = _load_image(path)
    sensitive = _path_strings(path) | _mtime_strings(path) | _image_exif_strings(path)
    return SourceProbe(
        kind=SourceKind.IMAGE,
        fps=1.0,
        width=rgb.shape[1],
        height=rgb.shape[0],
        n_frames=1,
        duration_s=1.0,
        has_audio=False,
        content_sha256=_sha256(path),
        sensitive_strings=frozenset(sensitive),
    )


def _probe_folder(folder: Path, config: IngestConfig) -> SourceProbe:
    images = _folder_images(folder)
    if not images:
        raise InputError(folder, "folder holds no images (" + ", ".join(sorted(IMAGE_SUFFIXES)) + ")" + _dead_links(folder))
    sensitive = _path_strings(folder) | _mtime_strings(folder)
    pairs = []
    size: tuple[int, int] | None = None
    for image_path in images:
        _require_nonempty(image_path)
        image_size = _image_header_size(image_path)
        if size is None:
            size = image_size
        elif image_size != size:
            raise InputError(
                image_path,
                f"image is {image_size[0]}x{image_size[1]} but {images[0].name} is {size[0]}x{size[1]}; "
                "every image of a folder must have the same size",
            )
        sensitive |= {image_path.name, str(image_path.absolute())}
        if not image_path.stem.isdigit():
            # Numbered frames (0001.png) say nothing about the source, and frame numbers are everywhere.
            sensitive.add(image_path.stem)
        sensitive |= _mtime_strings(image_path) | _image_exif_strings(image_path)
        pairs.append([image_path.name, _sha256(image_path)])
    assert size is not None
    n_frames = len(images) if config.max_frames is None else min(len(images), config.max_frames)
    return SourceProbe(
        kind=SourceKind.IMAGE_FOLDER,
        fps=config.image_folder_fps,
        width=size[0],
        height=size[1],
        n_frames=n_frames,
        duration_s=n_frames / config.image_folder_fps,
        has_audio=False,
        content_sha256=sha256_bytes(canonical_json(sorted(pairs))),
        sensitive_strings=frozenset(s for s in sensitive if s),
    )


def _folder_images(folder: Path) -> list[Path]:
    """Image files directly in ``folder``, in natural order of their names (frame2 before frame10).

    Hidden files are skipped: ``._IMG_0001.jpg`` is macOS metadata, not an image.
    """
    try:
        entries = list(folder.iterdir())
    except OSError as exc:
        raise InputError(folder, f"cannot list the folder ({exc.strerror or exc})") from exc
    images = [
        p for p in entries
        if p.suffix.lower() in IMAGE_SUFFIXES and not p.name.startswith(".") and p.is_file()
    ]  # fmt: skip
    ignored = len(entries) - len(images)
    if ignored:
        logger.info("ignoring %d entries of an image folder that are not images", ignored)
    return sorted(images, key=lambda p: (_natural_key(p.name), p.name))


def _dead_links(folder: Path) -> str:
    """Why a folder's image-named entries are not images, when they are links that loop or
    lead nowhere: otherwise "no images" would hide that every frame is there by name."""
    try:
        dead = sorted(p.name for p in folder.iterdir() if p.is_symlink() and not p.exists())
    except OSError:
        return ""
    if not dead:
        return ""
    shown = ", ".join(dead[:3]) + (f" and {len(dead) - 3} more" if len(dead) > 3 else "")
    return f"; {len(dead)} symbolic link(s) in it loop or lead nowhere ({shown})"


def _natural_key(name: str) -> tuple:
    # re.split with a group alternates text and digits, so positions always compare like with like.
    return tuple(int(part) if i % 2 else part.lower() for i, part in enumerate(re.split(r"(\d+)", name)))


def _load_image(path: Path) -> np.ndarray:
    """(H, W, 3) uint8 RGB of an image file, turned upright by its EXIF orientation."""
    _require_nonempty(path)
    try:
        with Image.open(path) as image:
            upright = ImageOps.exif_transpose(image)
            return np.asarray(upright.convert("RGB"), dtype=np.uint8).copy()
    except UnidentifiedImageError as exc:
        raise InputError(path, "not a readable image (not an image format Pillow recognises)") from exc
    except Image.DecompressionBombError as exc:
        raise InputError(path, f"image is too large to read safely ({exc})") from exc
    except (OSError, ValueError, SyntaxError) as exc:
        # Pillow raises SyntaxError for some malformed PNG chunks.
        raise InputError(path, f"corrupt or truncated image: {_reason(exc)}") from exc


def _image_header_size(path: Path) -> tuple[int, int]:
    """(width, height) pixels of the upright image, from its header only."""
    try:
        with Image.open(path) as image:
            width, height = image.size
            if image.getexif().get(_EXIF_ORIENTATION) in _ORIENTATIONS_SWAPPING_AXES:
                width, height = height, width
    except UnidentifiedImageError as exc:
        raise InputError(path, "not a readable image (not an image format Pillow recognises)") from exc
    except (OSError, ValueError, SyntaxError) as exc:
        raise InputError(path, f"corrupt or truncated image: {_reason(exc)}") from exc
    return width, height


def _check_size(path: Path, rgb: np.ndarray, probe: SourceProbe) -> np.ndarray:
    if rgb.shape[:2] != (probe.height, probe.width):
        raise InputError(
            path, f"image is {rgb.shape[1]}x{rgb.shape[0]} but the source was probed as {probe.width}x{probe.height}"
        )
    return rgb


def _image_exif_strings(path: Path) -> set[str]:
    """Identifying EXIF values (dates, camera make/model/serial, owner, comments, GPS) and text chunks.

    XMP packets are not parsed: their values are not listed.
    """
    found: set[str] = set()
    try:
        with Image.open(path) as image:
            exif = image.getexif()
            tags = list(exif.items()) + list(exif.get_ifd(_EXIF_IFD).items())
            gps = dict(exif.get_ifd(_GPS_IFD))
            # PNG text chunks before the pixels (Author, Comment, Creation Time), the JPEG comment.
            # ``image.text`` would also find those after the pixels, but decodes the whole image.
            tags += [(None, value) for value in image.info.values() if isinstance(value, str)]
            comment = image.info.get("comment")
            if isinstance(comment, bytes):
                tags.append((None, comment.decode("utf-8", errors="ignore")))
    except Exception as exc:  # noqa: BLE001 - a broken EXIF block must not stop ingest
        logger.warning("cannot read the EXIF metadata of an image (%s); its values are not listed as sensitive", exc)
        return found
    for tag, value in tags + list(gps.items()):
        if isinstance(value, str):
            _add_text(found, value)
        elif isinstance(value, bytes) and tag in _EXIF_XP_TAGS:
            _add_text(found, value.decode("utf-16-le", errors="ignore"))
        elif isinstance(value, bytes) and tag == _EXIF_USER_COMMENT:
            # The first 8 bytes name the character code.
            _add_text(found, value[8:].decode("utf-8", errors="ignore"))
        # Other bytes are binary (maker notes, version numbers) and numbers are generic (sizes,
        # exposure), except GPS coordinates, handled below.
    for value_tag, ref_tag in _GPS_COORDINATES:
        degrees = _gps_degrees(gps.get(value_tag), gps.get(ref_tag))
        if degrees is not None:
            found.add(f"{degrees:.4f}")
            found.add(f"{abs(degrees):.4f}")
    return found


def _gps_degrees(value, ref) -> float | None:
    """Signed decimal degrees of an EXIF (degrees, minutes, seconds) triple, or None."""
    try:
        d, m, s = (float(v) for v in value)
    except (TypeError, ValueError, ZeroDivisionError):
        return None
    degrees = d + m / 60 + s / 3600
    return -degrees if isinstance(ref, str) and ref.strip().upper() in {"S", "W"} else degrees


# --- shared ---------------------------------------------------------------------------------


def _require_nonempty(path: Path) -> None:
    try:
        size = path.stat().st_size
    except OSError as exc:
        raise InputError(path, f"cannot read the file ({exc.strerror or exc})") from exc
    if size == 0:
        raise InputError(path, "file is empty (0 bytes)")


def _sha256(path: Path) -> str:
    try:
        return sha256_file(path)
    except OSError as exc:
        raise InputError(path, f"cannot read the file ({exc.strerror or exc})") from exc


def _reason(exc: BaseException) -> str:
    """A short human reason from an exception, without the file name PyAV appends."""
    text = getattr(exc, "strerror", None) or str(exc) or type(exc).__name__
    text = text.strip().rstrip(".")
    return text[:1].lower() + text[1:]


def _path_strings(path: Path) -> set[str]:
    names = {path.name, path.stem, str(path), str(path.absolute())}
    try:
        names.add(str(path.resolve()))
    except OSError:
        pass
    return {n for n in names if n and n != "."}


def _mtime_strings(path: Path) -> set[str]:
    """The modification time as ``YYYY-MM-DD`` and ``YYYY-MM-DDTHH:MM:SS``, UTC."""
    try:
        mtime = dt.datetime.fromtimestamp(path.stat().st_mtime, tz=dt.timezone.utc)
    except (OSError, OverflowError, ValueError):
        return set()
    return {mtime.strftime("%Y-%m-%d"), mtime.strftime("%Y-%m-%dT%H:%M:%S")}


def _add_tag(found: set[str], key: str, value: str) -> None:
    if key.lower() in _FORMAT_TAG_KEYS or _FFMPEG_SIGNATURE.match(str(value).strip()):
        return
    _add_text(found, str(value))


def _add_text(found: set[str], value: str) -> None:
    """Add a metadata value, and a date in it also in the ISO forms an output could carry."""
    text = value.replace("\x00", "").strip()
    if len(text) < _MIN_SENSITIVE_LEN:
        return
    found.add(text)
    match = _DATETIME.match(text)
    if match:
        year, month, day, hour, minute, second = match.groups()
        found.add(f"{year}-{month}-{day}")
        if hour is not None:
            found.add(f"{year}-{month}-{day}T{hour}:{minute}:{second}")
