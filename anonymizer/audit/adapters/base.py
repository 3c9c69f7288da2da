"""The two model interfaces of the audit, and what every adapter shares.

A **describer** turns frames sampled from a video into a text description; a **judge** scores
how similar two descriptions are (a percentage) with a short rationale. Frames travel as JPEG
bytes, so the bytes an adapter sends are the bytes the response cache hashes.
"""

from __future__ import annotations

import io
import ipaddress
from dataclasses import dataclass
from typing import Protocol, Sequence, runtime_checkable
from urllib.parse import urlparse

import numpy as np

from anonymizer.core.errors import AnonymizerError

JpegFrame = bytes  # one frame, JPEG-encoded RGB


@dataclass(frozen=True)
class Judgement:
    """A judge's answer: similarity in percent (0-100) and why."""

    similarity_pct: float
    rationale: str

    def __post_init__(self) -> None:
        if not 0.0 <= self.similarity_pct <= 100.0:
            raise ValueError(f"similarity must lie in 0-100, got {self.similarity_pct}")


@runtime_checkable
class Describer(Protocol):
    """Frames of one video -> a description of what the person does."""

    name: str  # adapter name, as registered
    model: str

    def describe(self, frames: Sequence[JpegFrame], prompt: str) -> str: ...


@runtime_checkable
class Judge(Protocol):
    """Two descriptions -> how similar the actions they describe are."""

    name: str
    model: str

    def judge(self, first: str, second: str, prompt: str) -> Judgement: ...


def is_stand_in(adapter) -> bool:
    """Whether an adapter (or the one a reliable wrapper holds) is a fake or a dry run: it says
    so with ``stand_in = True``, or its registered name starts with ``fake``."""
    inner = getattr(adapter, "inner", adapter)
    return bool(getattr(inner, "stand_in", False)) or str(getattr(inner, "name", "")).startswith("fake")


class AdapterError(AnonymizerError):
    """A model call failed for good (bad key, bad request, unusable answer, remote refused)."""

    def __init__(self, adapter: str, problem: str):
        self.adapter = adapter
        self.problem = problem
        super().__init__(f"{adapter}: {problem}")


class TransientAdapterError(AdapterError):
    """A model call failed in a way a retry may fix (timeout, connection, 429, 5xx)."""


class AnswerTooLargeError(AdapterError):
    """An answer passed the configured size (``max_answer_bytes``); it is refused, not truncated:
    a cut description or judgement would be scored as if it were whole."""


def check_answer_size(adapter: str, text: str, max_answer_bytes: int) -> str:
    """``text`` itself, or :class:`AnswerTooLargeError` when its UTF-8 form is longer than the cap."""
    size = len(text.encode("utf-8"))
    if size > max_answer_bytes:
        raise AnswerTooLargeError(adapter, f"the answer holds {size} bytes of text, more than max_answer_bytes = {max_answer_bytes}")
    return text


def is_loopback(base_url: str | None) -> bool:
    """True when ``base_url`` names this machine (127.0.0.0/8, ::1, localhost)."""
    if not base_url:
        return False
    host = urlparse(base_url).hostname or ""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def require_local_or_allowed(adapter: str, base_url: str | None, allow_remote: bool) -> None:
    """Refuse a host other than this machine unless the config allows remote calls.

    Source frames show children: they leave the machine only on the steward's explicit choice.
    """
    if allow_remote or is_loopback(base_url):
        return
    where = urlparse(base_url).hostname if base_url else "the provider's default host"
    raise AdapterError(adapter, f"refusing to send frames or descriptions to {where}; set allow_remote = true to allow it")


def encode_jpeg(frame_rgb: np.ndarray, max_side_px: int, quality: int = 85) -> JpegFrame:
    """(H, W, 3) uint8 RGB -> JPEG bytes, shrunk so its longer side is at most ``max_side_px``.

    Encoding is deterministic for the same pixels, so cache keys repeat across runs.
    """
    from PIL import Image

    image = Image.fromarray(np.ascontiguousarray(frame_rgb, dtype=np.uint8), mode="RGB")
    scale = max_side_px / max(image.size)
    if scale < 1.0:
        image = image.resize((max(1, round(image.width * scale)), max(1, round(image.height * scale))), Image.BILINEAR)
    out = io.BytesIO()
    image.save(out, format="JPEG", quality=quality, optimize=False)
    return out.getvalue()


def decode_jpeg(frame: JpegFrame) -> np.ndarray:
    """JPEG bytes -> (H, W, 3) uint8 RGB."""
    from PIL import Image

    with Image.open(io.BytesIO(frame)) as image:
        return np.asarray(image.convert("RGB"))


# What a chat-model judge is asked to answer with, after the configured prompt.
JUDGE_ANSWER_FORMAT = (
    'Answer with one JSON object and nothing else: {"similarity": <a number from 0 to 100>, '
    '"rationale": "<one short sentence>"}.'
)


def judge_request(first: str, second: str) -> str:
    """The user message that puts two descriptions before a chat-model judge."""
    return f"Description 1:\n{first.strip()}\n\nDescription 2:\n{second.strip()}"


def parse_judgement(adapter: str, text: str) -> Judgement:
    """A chat model's answer -> :class:`Judgement`.

    Accepts the JSON object asked for (also inside a code fence or prose), else a lone
    percentage ("72%"). Anything else is an :class:`AdapterError`: a score is never guessed.
    """
    import json
    import re

    for match in re.finditer(r"\{[^{}]*\}", text, flags=re.DOTALL):
        try:
            payload = json.loads(match.group(0))
        except json.JSONDecodeError:
            continue
        if isinstance(payload, dict) and "similarity" in payload:
            try:
                value = float(str(payload["similarity"]).strip().rstrip("%"))
            except ValueError:
                break
            if 0.0 <= value <= 100.0:
                return Judgement(value, str(payload.get("rationale", "")).strip())
            raise AdapterError(adapter, f"similarity {value} outside 0-100")
    percents = re.findall(r"(\d+(?:\.\d+)?)\s*%", text)
    if len(percents) == 1 and 0.0 <= float(percents[0]) <= 100.0:
        return Judgement(float(percents[0]), text.strip()[:300])
    raise AdapterError(adapter, "the judge's answer holds no similarity score")
