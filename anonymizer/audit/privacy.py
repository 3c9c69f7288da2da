"""Privacy scan: no output file may hold a source name, path, tag, timestamp or the secret.

The scan reads every file's raw bytes, and the decompressed messages of MCAP files (their
chunks are zstd-compressed, so a raw scan alone would miss text inside them). Names are matched
as whole tokens, and a name that is a lone word only where it is used as a name (see the
comment above :class:`_Needle`). What it looks for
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
from typing import Iterator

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


# How a token is matched, and why.
#
# Every token is matched as a whole token: the characters on either side of it, where the
# token itself starts or ends with a letter or digit, must not be ASCII letters or digits. A
# source's name inside a longer word ("loop" in "loops") is not that name. The test is the same
# on text and on binary files, where a byte outside [A-Za-z0-9] is a boundary: "_" and "-" are
# boundaries, so "IMG_0042" is still found in "IMG_0042_frames.json".
#
# A token that is a lone word (letters only: the stem of "text.mp4", "loop.mp4", "zero.mp4")
# cannot be told from the same word of the language, which a README ("exits non-zero"), a
# Croissant file or a protobuf schema in an MCAP shard ("text", "LINE_LOOP") holds for its own
# reasons. Such a token is a leak only where it is used as a name:
#   - followed by a file extension: "loop.json", "loop.mcap";
#   - a component of a path: next to a "/" or "\" ("clips/loop/", "loop/frames.json"), unless
#     that path is a URL ("https://example.org/zero/": a link of the card, not a source) or the
#     word is a media type before its subtype ("text/plain").
# The file name itself ("text.mp4"), the paths, timestamps and metadata values are not lone
# words, so they are found wherever they stand as tokens. The secret is found anywhere: it is
# random, and a piece of it inside longer hex is still the secret.
_WORD_CHARS = frozenset(b"ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789")
_PATH_SEPARATORS = frozenset(b"/\\")
_MEDIA_TYPES = frozenset({"application", "audio", "example", "font", "haptics", "image", "message", "model", "multipart", "text", "video"})
_MAX_EXTENSION = 5  # characters of a file extension
_URL_LOOKBACK = 512  # characters searched back for the "://" of a URL around a path
_RUN_STOPS = frozenset(b" \t\r\n\"'<>()[]{},;|`")


@dataclass(frozen=True)
class _Needle:
    data: bytes
    unit: int  # bytes per character: 1 (UTF-8), 2 (UTF-16-LE)
    what: str
    word: str = ""  # the token, when it is a lone word matched only where used as a name
    whole_token: bool = True


def _needles(token: SensitiveToken) -> list[_Needle]:
    """The token's byte forms, ASCII-lowercased like the data they are searched in (so any case
    of an ASCII name matches); the upper and lower forms cover the case of other letters."""
    variants = {token.text, token.text.lower(), token.text.upper()}
    word = token.text if token.text.isalpha() else ""
    forms = {(v.encode(encoding).lower(), unit) for v in variants for encoding, unit in (("utf-8", 1), ("utf-16-le", 2))}
    return [_Needle(data, unit, token.what, word) for data, unit in sorted(forms) if len(data) >= _MIN_TOKEN]


def _char(data: bytes, i: int, unit: int) -> int | None:
    """The ASCII code of the character at byte ``i`` (None: outside the data; 0x80: not ASCII)."""
    if i < 0 or i + unit > len(data):
        return None
    if unit == 2 and data[i + 1] != 0:
        return 0x80
    return data[i] if data[i] < 0x80 else 0x80


def _whole_token(data: bytes, start: int, end: int, needle: _Needle) -> bool:
    u = needle.unit
    if _char(data, start, u) in _WORD_CHARS and _char(data, start - u, u) in _WORD_CHARS:
        return False
    return not (_char(data, end - u, u) in _WORD_CHARS and _char(data, end, u) in _WORD_CHARS)


def _in_url(data: bytes, start: int, unit: int) -> bool:
    """Whether the run of characters that ends at ``start`` holds a URL's "://"."""
    run = bytearray()
    i = start - unit
    while i >= 0 and len(run) < _URL_LOOKBACK:
        c = _char(data, i, unit)
        if c is None or c < 0x20 or c in _RUN_STOPS or c == 0x80:
            break
        run.append(c)
        i -= unit
    return b"//:" in run  # read backwards


def _used_as_name(data: bytes, start: int, end: int, needle: _Needle) -> bool:
    """Whether a lone-word token at ``data[start:end]`` stands as a file or folder name."""
    u = needle.unit
    after = _char(data, end, u)
    if after == ord("."):
        n = 0
        while n <= _MAX_EXTENSION and _char(data, end + (n + 1) * u, u) in _WORD_CHARS:
            n += 1
        if 1 <= n <= _MAX_EXTENSION:
            return True
    before = _char(data, start - u, u)
    slash_after = after in _PATH_SEPARATORS and not (after == ord("/") and needle.word.lower() in _MEDIA_TYPES)
    return (before in _PATH_SEPARATORS or slash_after) and not _in_url(data, start, u)


def _occurs_in(needle: _Needle, data: bytes, lo: int, hi: int) -> bool:
    """Whether ``needle`` occurs in ``data`` starting at a byte in [lo, hi) (``data`` holds the
    context around that range: :data:`_WINDOW_BEFORE` bytes before, :func:`_after` after)."""
    start = data.find(needle.data, lo)
    while 0 <= start < hi:
        end = start + len(needle.data)
        if not needle.whole_token or (_whole_token(data, start, end, needle) and (not needle.word or _used_as_name(data, start, end, needle))):
            return True
        start = data.find(needle.data, start + 1)
    return False


def _mcap_payloads(path: Path) -> Iterator[bytes]:
    """Each message's payload of an MCAP file, then its metadata records."""
    from mcap.reader import make_reader

    with open(path, "rb") as handle:
        reader = make_reader(handle)
        for schema, channel, message in reader.iter_messages():
            yield message.data
        for meta in reader.iter_metadata():
            yield repr(meta.metadata).encode("utf-8")


# Files are scanned in windows of this many bytes, so the scan's memory does not grow with a
# file's size (a long session's MCAP shard or mesh video) ...
_WINDOW = 4 << 20
# ... each read with this much context before it: a URL's lookback (UTF-16) and a character.
_WINDOW_BEFORE = 2 * (_URL_LOOKBACK + 2)


def _after(needles: list[_Needle]) -> int:
    """Bytes of context a window needs after its range: the longest needle, a file extension and
    its dot (UTF-16), and a timestamp's length."""
    return max([len(n.data) for n in needles] + [0]) + 2 * (_MAX_EXTENSION + 3) + 32


class _Scan:
    """Findings of one file, gathered over windows of its content (each needle once)."""

    def __init__(self, name: str, needles: list[_Needle]):
        self.name = name
        self.needles = needles
        encoded_name = name.encode("utf-8").lower()
        self.found = {n.what for n in needles if _occurs_in(n, encoded_name, 0, len(encoded_name))}
        self.timestamp = False

    def window(self, data: bytes, lo: int, hi: int) -> None:
        """Look for every needle starting in ``data[lo:hi]``; the rest of ``data`` is context."""
        lowered = data.lower()
        for needle in self.needles:
            if needle.what not in self.found and _occurs_in(needle, lowered, lo, hi):
                self.found.add(needle.what)
        if not self.timestamp:
            self.timestamp = any(lo <= m.start() < hi for m in _TIMESTAMP.finditer(data, max(0, lo - 1), hi + 32))

    def whole(self, data: bytes) -> None:
        self.window(data, 0, len(data))

    def findings(self) -> list[LeakFinding]:
        whats = list(dict.fromkeys(n.what for n in self.needles if n.what in self.found))
        return [LeakFinding(file=self.name, what=w) for w in whats] + (
            [LeakFinding(file=self.name, what="date and time stamp")] if self.timestamp else []
        )


def _scan_file(scan: _Scan, path: Path) -> int:
    """Feed a file's bytes to ``scan`` window by window; return its size."""
    size = path.stat().st_size
    after = _after(scan.needles)
    with open(path, "rb") as handle:
        for start in range(0, size, _WINDOW):
            begin = max(0, start - _WINDOW_BEFORE)
            handle.seek(begin)
            data = handle.read(start + _WINDOW + after - begin)
            scan.window(data, start - begin, min(start + _WINDOW, size) - begin)
    return size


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


def _needle_list(tokens: list[SensitiveToken], secret: bytes | None) -> list[_Needle]:
    needles: list[_Needle] = []
    for token in tokens:
        if len(token.text) >= _MIN_TOKEN:
            needles.extend(_needles(token))
    if secret:
        needles.append(_Needle(secret.lower(), 1, "steward secret", whole_token=False))
        needles.append(_Needle(secret.hex().encode(), 1, "steward secret", whole_token=False))
    return needles


def scan_bytes(name: str, data: bytes, tokens: list[SensitiveToken], secret: bytes | None) -> list[LeakFinding]:
    """Findings in one file's content before it is written (``name``: its path relative to the output)."""
    scan = _Scan(name, _needle_list(tokens, secret))
    scan.whole(data)
    return scan.findings()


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
    needles = _needle_list(tokens, secret)
    for path in sorted(p for p in root.rglob("*") if p.is_file()):
        rel = path.relative_to(root).as_posix()
        scan = _Scan(rel, needles)
        size = _scan_file(scan, path)
        if path.suffix == ".mcap":
            # Payloads are searched one by one (each is whole: a string never spans two), in
            # their decompressed form, so a compressed chunk hides nothing.
            try:
                for payload in _mcap_payloads(path):
                    scan.whole(payload)
                    size += len(payload) + 1
            except Exception as exc:  # noqa: BLE001 - an unreadable shard is a finding, not a crash
                findings.append(LeakFinding(file=rel, what=f"unreadable MCAP ({type(exc).__name__})"))
        suffix = path.suffix.lower()
        if suffix in _VIDEO_SUFFIXES:
            audio += _audio_streams(path)
            findings.extend(LeakFinding(file=rel, what=what) for what in _video_tags(path))
        if suffix in _IMAGE_SUFFIXES:
            findings.extend(LeakFinding(file=rel, what=what) for what in _image_metadata(path))
        files += 1
        total += size
        findings.extend(scan.findings())
    if findings:
        logger.warning("privacy scan: %d finding(s) under %s", len(findings), root)
    return PrivacyAudit(
        scanned_files=files,
        scanned_bytes=total,
        findings=findings,
        audio_streams_in_outputs=audio,
        passed=not findings and audio == 0,
    )
