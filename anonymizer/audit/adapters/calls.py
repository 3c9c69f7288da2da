"""How model calls are made: retries with backoff, a concurrency limit, and a response cache.

:class:`ReliableDescriber` and :class:`ReliableJudge` wrap any adapter. A call first looks in the
:class:`ResponseCache`, keyed by a hash of (adapter, model, prompt, inputs, call settings), so a
rerun costs nothing; otherwise it waits for one of ``max_concurrency`` slots, calls the adapter
and retries a :class:`TransientAdapterError` after ``backoff_s * 2**attempt`` seconds (times a
jitter of 0.5-1.5). Timeouts are the adapters' own (each passes ``timeout_s`` to its client).
"""

from __future__ import annotations

import json
import logging
import os
import random
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Sequence, TypeVar

from anonymizer.audit.adapters.base import AdapterError, Describer, JpegFrame, Judge, Judgement, TransientAdapterError
from anonymizer.core.hashing import sha256_bytes

logger = logging.getLogger(__name__)

CACHE_VERSION = "1"
_T = TypeVar("_T")


@dataclass(frozen=True)
class CallPolicy:
    retries: int = 3
    backoff_s: float = 1.0
    max_concurrency: int = 2

    @classmethod
    def from_config(cls, config) -> "CallPolicy":
        return cls(retries=config.retries, backoff_s=config.backoff_s, max_concurrency=config.max_concurrency)


class ResponseCache:
    """Responses on disk, one JSON file per key, written atomically. ``folder=None`` caches nothing."""

    def __init__(self, folder: Path | None):
        self.folder = Path(folder) if folder is not None else None
        self.hits = 0

    @staticmethod
    def key(kind: str, adapter: str, model: str, prompt: str, inputs: Sequence[bytes], settings: dict[str, Any]) -> str:
        """sha256 of the call: what it asks, of which model, with which inputs (each hashed)."""
        payload = {
            "cache_version": CACHE_VERSION,
            "kind": kind,
            "adapter": adapter,
            "model": model,
            "prompt": prompt,
            "inputs": [sha256_bytes(i) for i in inputs],
            "settings": settings,
        }
        return sha256_bytes(json.dumps(payload, sort_keys=True, separators=(",", ":")).encode("utf-8"))

    def _path(self, key: str) -> Path:
        assert self.folder is not None
        return self.folder / key[:2] / f"{key}.json"

    def get(self, key: str) -> dict | None:
        if self.folder is None:
            return None
        path = self._path(key)
        try:
            value = json.loads(path.read_text(encoding="utf-8"))
        except FileNotFoundError:
            return None
        except (OSError, json.JSONDecodeError):
            logger.warning("unreadable cached response %s; calling again", path.name)
            return None
        self.hits += 1
        return value

    def put(self, key: str, value: dict) -> None:
        if self.folder is None:
            return
        path = self._path(key)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f"{path.name}.{os.getpid()}.{threading.get_ident()}.tmp")
        tmp.write_text(json.dumps(value, sort_keys=True), encoding="utf-8")
        os.replace(tmp, path)


class _Caller:
    def __init__(self, adapter: str, policy: CallPolicy, sleep: Callable[[float], None]):
        self.adapter = adapter
        self.policy = policy
        self.sleep = sleep
        self.slots = threading.BoundedSemaphore(policy.max_concurrency)
        self.calls = 0  # adapter calls made (retries included)
        self._lock = threading.Lock()
        self._random = random.Random()

    def call(self, fn: Callable[[], _T]) -> _T:
        attempts = self.policy.retries + 1
        for attempt in range(attempts):
            try:
                with self.slots:
                    with self._lock:
                        self.calls += 1
                    return fn()
            except TransientAdapterError as exc:
                if attempt == attempts - 1:
                    raise AdapterError(self.adapter, f"gave up after {attempts} attempt(s): {exc.problem}") from exc
                with self._lock:
                    jitter = 0.5 + self._random.random()
                delay = self.policy.backoff_s * (2**attempt) * jitter
                logger.info("%s: %s; retrying in %.1f s", self.adapter, exc.problem, delay)
                self.sleep(delay)
        raise AssertionError("unreachable")


class _Reliable:
    """An adapter wrapped with the response cache, retries and the concurrency limit."""

    def __init__(
        self,
        inner: Describer | Judge,
        policy: CallPolicy,
        cache: ResponseCache | None = None,
        settings: dict[str, Any] | None = None,
        sleep: Callable[[float], None] = time.sleep,
    ):
        self.inner = inner
        self.policy = policy
        self.name = inner.name
        self.model = inner.model
        self.cache = cache or ResponseCache(None)
        self.settings = dict(settings or {})
        self._caller = _Caller(inner.name, policy, sleep)

    @property
    def calls(self) -> int:
        return self._caller.calls


class ReliableDescriber(_Reliable):
    """A describer with the response cache, retries and the concurrency limit."""

    def describe(self, frames: Sequence[JpegFrame], prompt: str, *, repeat: int = 0) -> str:
        """Describe ``frames``; ``repeat`` > 0 asks again for an independent description (its own cache entry)."""
        key = self.cache.key("describe", self.name, self.model, prompt, list(frames), {**self.settings, "repeat": repeat})
        cached = self.cache.get(key)
        if cached is not None:
            return cached["text"]
        text = self._caller.call(lambda: self.inner.describe(frames, prompt))
        if not isinstance(text, str) or not text.strip():
            raise AdapterError(self.name, "the describer returned no text")
        self.cache.put(key, {"text": text})
        return text


class ReliableJudge(_Reliable):
    """A judge with the response cache, retries and the concurrency limit."""

    def judge(self, first: str, second: str, prompt: str) -> Judgement:
        key = self.cache.key("judge", self.name, self.model, prompt, [first.encode("utf-8"), second.encode("utf-8")], self.settings)
        cached = self.cache.get(key)
        if cached is not None:
            return Judgement(cached["similarity_pct"], cached["rationale"])
        result = self._caller.call(lambda: self.inner.judge(first, second, prompt))
        if not isinstance(result, Judgement):
            raise AdapterError(self.name, f"the judge returned {type(result).__name__}, not a Judgement")
        self.cache.put(key, {"similarity_pct": result.similarity_pct, "rationale": result.rationale})
        return result
