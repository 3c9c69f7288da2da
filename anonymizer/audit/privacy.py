"""Privacy scan: no output file may hold a source name, path, tag, timestamp or the secret.

The scan reads every file's raw bytes, and the decompressed messages of MCAP files (their
chunks are zstd-compressed, so a raw scan alone would miss text inside them). What it looks for
is known only in memory; a finding names the file and the kind of text, never the text.

Besides the tokens of the sources, it flags what no output should carry whatever the source:
EXIF (and its GPS block) in an output image, container or stream tags of an output video other
than the format's own (brands, language, handler), any date-and-time stamp, and audio.
"""

from __future__ import annotations

import logging
import re
from dataclasses import dataclass
from pathlib import Path

import av

from anonymizer.audit.records import LeakFinding, PrivacyAudit

logger = logging.getLogger(__name__)

_MIN_TOKEN = 4
_VIDEO_SUFFIXES = {".mp4", ".mov", ".mkv", ".webm", ".avi"}
_IMAGE_SUFFIXES = {".jpg", ".jpeg", ".png", ".tif", ".tiff", ".webp", ".heic"}
# Tags every MP4/MKV muxer writes, which say nothing about a source.
_NEUTRAL_VIDEO_TAGS = {"major_brand", "minor_version", "compatible_brands", "language", "handler_name", "vendor_id"}
_NEUTRAL_TAG_VALUES = {"VideoHandler", "SoundHandler", "und", "[0][0][0][0]"}
# 2024-05-01T10:22:03 or 2024:05:01 10:22:03 (EXIF), with or without seconds' fractions.
_TIMESTAMP = re.compile(rb"(?<![0-9])(19|20)[0-9]{2}[-:](0[1-9]|1[0-2])[-:](0[1-9]|[12][0-9]|3[01])[T ]([01][0-9]|2[0-3]):[0-5][0-9]:[0-5][0-9]")


@dataclass(frozen=True)
class SensitiveToken:
    text: str
    what: str  # e.g. "source file name", "container tag", "steward secret"


def _needles(token: SensitiveToken) -> list[bytes]:
    variants = {token.text, token.text.lower(), token.text.upper()}
    out = []
    for v in variants:
        out.append(v.encode("utf-8"))
        out.append(v.encode("utf-16-le"))
    return [n for n in out if len(n) >= _MIN_TOKEN]


def _mcap_payloads(path: Path) -> bytes:
    from mcap.reader import make_reader

    parts = []
    with open(path, "rb") as handle:
        reader = make_reader(handle)
        for schema, channel, message in reader.iter_messages():
            parts.append(message.data)
        for meta in reader.iter_metadata():
            parts.append(repr(meta.metadata).encode("utf-8"))
    return b"\n".join(parts)


def _audio_streams(path: Path) -> int:
    try:
        with av.open(str(path)) as container:
            return len(container.streams.audio)
    except av.error.FFmpegError:
        return 0


def _image_metadata(path: Path) -> list[str]:
    """Kinds of metadata an output image carries (EXIF, GPS, text chunks)."""
    from PIL import Image

    found = []
    try:
        with Image.open(path) as image:
            exif = image.getexif()
            if len(exif):
                found.append("EXIF metadata in an image")
            if exif.get_ifd(0x8825):
                found.append("GPS metadata in an image")
            if any(isinstance(v, (str, bytes)) and k not in ("dpi",) for k, v in image.info.items() if k not in ("exif", "icc_profile")):
                found.append("text metadata in an image")
    except Exception as exc:  # noqa: BLE001 - an image the scan cannot open is a finding, not a crash
        found.append(f"unreadable image ({type(exc).__name__})")
    return found


def _video_tags(path: Path) -> list[str]:
    """Kinds of container or stream tags of an output video beyond the format's own."""
    try:
        with av.open(str(path)) as container:
            tags = [dict(container.metadata)] + [dict(stream.metadata) for stream in container.streams]
    except av.error.FFmpegError:
        return []
    found = []
    for n, group in enumerate(tags):
        extra = [k for k, v in group.items() if k not in _NEUTRAL_VIDEO_TAGS or (k in ("handler_name", "vendor_id") and v not in _NEUTRAL_TAG_VALUES)]
        if extra:
            found.append("container tag in a video" if n == 0 else "stream tag in a video")
    return sorted(set(found))


def _needle_list(tokens: list[SensitiveToken], secret: bytes | None) -> list[tuple[bytes, str]]:
    needles: list[tuple[bytes, str]] = []
    for token in tokens:
        if len(token.text) >= _MIN_TOKEN:
            needles.extend((n, token.what) for n in _needles(token))
    if secret:
        needles.append((secret, "steward secret"))
        needles.append((secret.hex().encode(), "steward secret"))
    return needles


def scan_bytes(name: str, data: bytes, tokens: list[SensitiveToken], secret: bytes | None) -> list[LeakFinding]:
    """Findings in one file's content before it is written (``name``: its path relative to the output)."""
    findings = []
    seen = set()
    for needle, what in _needle_list(tokens, secret):
        if what not in seen and (needle in data or needle in name.encode("utf-8")):
            findings.append(LeakFinding(file=name, what=what))
            seen.add(what)
    if _TIMESTAMP.search(data):
        findings.append(LeakFinding(file=name, what="date and time stamp"))
    return findings


def sensitive_tokens(path: Path, ingest_config) -> list[SensitiveToken]:
    """Every string that identifies one source: its names, paths, metadata values and timestamps."""
    from anonymizer.core.errors import AnonymizerError
    from anonymizer.ingest.source import probe_source

    path = Path(path)
    tokens = [
        SensitiveToken(path.name, "source file name"),
        SensitiveToken(path.stem, "source file name"),
        SensitiveToken(str(path.resolve()), "source path"),
        SensitiveToken(str(path.resolve().parent), "source folder path"),
    ]
    try:
        probe = probe_source(path, ingest_config)
    except AnonymizerError:
        return tokens
    tokens.extend(SensitiveToken(s, "source metadata or timestamp") for s in sorted(probe.sensitive_strings))
    return tokens


def scan_outputs(root: Path, tokens: list[SensitiveToken], secret: bytes | None) -> PrivacyAudit:
    """Scan every file under ``root`` for the tokens and the secret; count audio streams."""
    findings: list[LeakFinding] = []
    files = 0
    total = 0
    audio = 0
    for path in sorted(p for p in root.rglob("*") if p.is_file()):
        rel = path.relative_to(root).as_posix()
        data = path.read_bytes()
        if path.suffix == ".mcap":
            try:
                data = data + b"\n" + _mcap_payloads(path)
            except Exception as exc:  # noqa: BLE001 - an unreadable shard is a finding, not a crash
                findings.append(LeakFinding(file=rel, what=f"unreadable MCAP ({type(exc).__name__})"))
        suffix = path.suffix.lower()
        if suffix in _VIDEO_SUFFIXES:
            audio += _audio_streams(path)
            findings.extend(LeakFinding(file=rel, what=what) for what in _video_tags(path))
        if suffix in _IMAGE_SUFFIXES:
            findings.extend(LeakFinding(file=rel, what=what) for what in _image_metadata(path))
        files += 1
        total += len(data)
        findings.extend(scan_bytes(rel, data, tokens, secret))
    if findings:
        logger.warning("privacy scan: %d finding(s) under %s", len(findings), root)
    return PrivacyAudit(
        scanned_files=files,
        scanned_bytes=total,
        findings=findings,
        audio_streams_in_outputs=audio,
        passed=not findings and audio == 0,
    )
