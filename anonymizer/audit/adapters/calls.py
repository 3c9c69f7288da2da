"""How model calls are made: retries with backoff, a concurrency limit, and a response cache.

:class:`ReliableDescriber` and :class:`ReliableJudge` wrap any adapter. A call first looks in the
:class:`ResponseCache`, keyed by a hash of (adapter, model, prompt, inputs, call settings), so a
rerun costs nothing; otherwise it waits for one of ``max_concurrency`` slots, calls the adapter
and retries a :class:`TransientAdapterError` after ``backoff_s * 2**attempt`` seconds (times a
jitter of 0.5-1.5). Timeouts are the adapters' own (each passes ``timeout_s`` to its client).
An answer longer than ``max_answer_bytes`` is refused whatever the adapter, before it is cached.
"""

from __future__ import annotations

import json
import logging
import os
import random
import re
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Sequence, TypeVar

from anonymizer.audit.adapters.base import (
    AdapterError,
    Describer,
    JpegFrame,
    Judge,
    Judgement,
    TransientAdapterError,
    check_answer_size,
)
from anonymizer.core.hashing import sha256_bytes
from anonymizer.core.sealing import write_bytes_sealed

logger = logging.getLogger(__name__)

CACHE_VERSION = "2"  # 2: entries under v2/, descriptions of originals kept apart from the outputs
_T = TypeVar("_T")


@dataclass(frozen=True)
class CallPolicy:
    retries: int = 3
    backoff_s: float = 1.0
    max_concurrency: int = 2
    max_answer_bytes: int = 64 * 1024  # of UTF-8 text; any adapter's longer answer is refused

    @classmethod
    def from_config(cls, config) -> "CallPolicy":
        return cls(
            retries=config.retries,
            backoff_s=config.backoff_s,
            max_concurrency=config.max_concurrency,
            max_answer_bytes=config.max_answer_bytes,
        )


# Where entries lay before the cache had a version folder: <folder>/<2 hex>/<64 hex>.json.
_OLD_LAYOUT = re.compile(r"[0-9a-f]{2}/[0-9a-f]{64}\.json")


class ResponseCache:
    """Responses on disk, one JSON file per key, written atomically. ``folder=None`` caches nothing.

    The cache is bounded: past ``max_entries`` responses or ``max_bytes`` on disk, the least
    recently used entries (by file time; a hit refreshes it) are deleted. A response larger
    than ``max_bytes`` on its own is not kept. Entries live under ``v<CACHE_VERSION>/``;
    entries of the layout before it, unreachable now, are deleted when the cache is first used:
    the ones an earlier version left beside the outputs held descriptions of original videos.
    """

    def __init__(self, folder: Path | None, *, max_entries: int = 20_000, max_bytes: int = 64 * 2**20):
        self.folder = Path(folder) if folder is not None else None
        self.max_entries = max_entries
        self.max_bytes = max_bytes
        self.hits = 0
        self._lock = threading.Lock()
        self._index: dict[Path, tuple[float, int]] | None = None  # path -> (last use, bytes)
        self._bytes = 0

    @property
    def root(self) -> Path:
        assert self.folder is not None
        return self.folder / f"v{CACHE_VERSION}"

    def _load_index(self) -> dict[Path, tuple[float, int]]:
        """Entries on disk, read once per process; later changes are tracked in memory."""
        if self._index is None:
            assert self.folder is not None
            self._drop_old_layout()
            self._index = {}
            for path in self.root.glob("*/*.json"):
                try:
                    stat = path.stat()
                except FileNotFoundError:
                    continue
                self._index[path] = (stat.st_mtime, stat.st_size)
            self._bytes = sum(size for _, size in self._index.values())
            self._evict()
        return self._index

    def _drop_old_layout(self) -> None:
        assert self.folder is not None
        if not self.folder.is_dir():
            return
        removed = 0
        for path in self.folder.glob("*/*.json"):
            if _OLD_LAYOUT.fullmatch(path.relative_to(self.folder).as_posix()):
                path.unlink(missing_ok=True)
                removed += 1
                try:
                    path.parent.rmdir()
                except OSError:
                    pass  # not empty yet
        if removed:
            logger.info("response cache: removed %d entries of an earlier layout from %s", removed, self.folder)

    def _evict(self) -> None:
        index = self._index
        assert index is not None
        if len(index) <= self.max_entries and self._bytes <= self.max_bytes:
            return
        for path in sorted(index, key=lambda p: index[p][0]):
            if len(index) <= self.max_entries and self._bytes <= self.max_bytes:
                break
            path.unlink(missing_ok=True)
            self._bytes -= index.pop(path)[1]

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
        return self.root / key[:2] / f"{key}.json"

    def get(self, key: str) -> dict | None:
        if self.folder is None:
            return None
        path = self._path(key)
        with self._lock:
            index = self._load_index()
        try:
            value = json.loads(path.read_text(encoding="utf-8"))
        except FileNotFoundError:
            return None
        except (OSError, json.JSONDecodeError):
            logger.warning("unreadable cached response %s; calling again", path.name)
            return None
        now = time.time()
        try:
            os.utime(path, (now, now))
        except FileNotFoundError:
            return value  # evicted by another thread meanwhile; the value read is still good
        with self._lock:
            if path in index:
                index[path] = (now, index[path][1])
            self.hits += 1
        return value

    @property
    def entries(self) -> int:
        """Responses the cache holds (0 without a folder)."""
        if self.folder is None:
            return 0
        with self._lock:
            return len(self._load_index())

    @property
    def bytes(self) -> int:
        """Bytes the cache's responses take on disk."""
        if self.folder is None:
            return 0
        with self._lock:
            self._load_index()
            return self._bytes

    def put(self, key: str, value: dict) -> None:
        if self.folder is None:
            return
        data = json.dumps(value, sort_keys=True).encode("utf-8")
        if len(data) > self.max_bytes:
            logger.warning("response of %d bytes not cached: the cache keeps at most %d", len(data), self.max_bytes)
            return
        path = self._path(key)
        write_bytes_sealed(path, data, unique=True)  # several workers may answer the same call
        with self._lock:
            index = self._load_index()
            if path in index:
                self._bytes -= index[path][1]
            index[path] = (time.time(), len(data))
            self._bytes += len(data)
            self._evict()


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
    """An adapter wrapped with the response cache, retries and the concurrency limit.

    ``private_cache`` keeps the answers a call marks private (what a model said about an
    original video, or a judgement of such a text), apart from ``cache``, which may lie beside
    the outputs; without it both kinds go to ``cache``.
    """

    def __init__(
        self,
        inner: Describer | Judge,
        policy: CallPolicy,
        cache: ResponseCache | None = None,
        settings: dict[str, Any] | None = None,
        sleep: Callable[[float], None] = time.sleep,
        private_cache: ResponseCache | None = None,
    ):
        self.inner = inner
        self.policy = policy
        self.name = inner.name
        self.model = inner.model
        self.cache = cache or ResponseCache(None)
        self.private_cache = private_cache or self.cache
        self.settings = dict(settings or {})
        self._caller = _Caller(inner.name, policy, sleep)

    @property
    def calls(self) -> int:
        return self._caller.calls

    def _cache_for(self, private: bool) -> ResponseCache:
        return self.private_cache if private else self.cache

    def _bounded(self, text: str) -> str:
        # Checked here too, for every adapter: an oversized answer is neither cached nor passed on.
        return check_answer_size(self.name, text, self.policy.max_answer_bytes)


class ReliableDescriber(_Reliable):
    """A describer with the response cache, retries and the concurrency limit."""

    def describe(self, frames: Sequence[JpegFrame], prompt: str, *, repeat: int = 0, private: bool = True) -> str:
        """Describe ``frames``; ``repeat`` > 0 asks again for an independent description (its own cache entry).

        ``private=False`` only for frames that show no source pixel (a mesh video): the
        description is then cached in ``cache``, else in ``private_cache``.
        """
        cache = self._cache_for(private)
        key = cache.key("describe", self.name, self.model, prompt, list(frames), {**self.settings, "repeat": repeat})
        cached = cache.get(key)
        if cached is not None:
            return cached["text"]
        text = self._caller.call(lambda: self.inner.describe(frames, prompt))
        if not isinstance(text, str) or not text.strip():
            raise AdapterError(self.name, "the describer returned no text")
        cache.put(key, {"text": self._bounded(text)})
        return text


class ReliableJudge(_Reliable):
    """A judge with the response cache, retries and the concurrency limit."""

    def judge(self, first: str, second: str, prompt: str, *, private: bool = True) -> Judgement:
        """Score two descriptions; ``private=False`` only when neither describes an original
        video (a rationale may repeat what a description says)."""
        cache = self._cache_for(private)
        key = cache.key("judge", self.name, self.model, prompt, [first.encode("utf-8"), second.encode("utf-8")], self.settings)
        cached = cache.get(key)
        if cached is not None:
            return Judgement(cached["similarity_pct"], cached["rationale"])
        result = self._caller.call(lambda: self.inner.judge(first, second, prompt))
        if not isinstance(result, Judgement):
            raise AdapterError(self.name, f"the judge returned {type(result).__name__}, not a Judgement")
        cache.put(key, {"similarity_pct": result.similarity_pct, "rationale": self._bounded(result.rationale)})
        return result
