"""Privacy scan: no output file may hold a source name, path, tag, timestamp or the secret.

The scan reads every file's raw bytes, and the decompressed messages of MCAP files (their
chunks are zstd-compressed, so a raw scan alone would miss text inside them). What it looks for
is known only in memory; a finding names the file and the kind of text, never the text.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import av

from anonymizer.audit.records import LeakFinding, PrivacyAudit

logger = logging.getLogger(__name__)

_MIN_TOKEN = 4
_VIDEO_SUFFIXES = {".mp4", ".mov", ".mkv", ".webm", ".avi"}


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


def scan_outputs(root: Path, tokens: list[SensitiveToken], secret: bytes | None) -> PrivacyAudit:
    """Scan every file under ``root`` for the tokens and the secret; count audio streams."""
    needles: list[tuple[bytes, str]] = []
    for token in tokens:
        if len(token.text) >= _MIN_TOKEN:
            needles.extend((n, token.what) for n in _needles(token))
    if secret:
        needles.append((secret, "steward secret"))
        needles.append((secret.hex().encode(), "steward secret"))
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
        if path.suffix in _VIDEO_SUFFIXES:
            audio += _audio_streams(path)
        files += 1
        total += len(data)
        seen = set()
        for needle, what in needles:
            if what not in seen and (needle in data or needle in rel.encode("utf-8")):
                findings.append(LeakFinding(file=rel, what=what))
                seen.add(what)
    if findings:
        logger.warning("privacy scan: %d finding(s) under %s", len(findings), root)
    return PrivacyAudit(
        scanned_files=files,
        scanned_bytes=total,
        findings=findings,
        audio_streams_in_outputs=audio,
        passed=not findings and audio == 0,
    )
