"""The HTTP client the chat adapters talk through: it bounds what a model server may send back.

A model server is not trusted to answer sensibly. Without a bound, a server that answered 50 MB
had the whole body read into memory, cached, and posted back twice in every judge request. Here
the body is counted while it is read, and the call fails as soon as it passes the cap (or at
once, when the declared ``Content-Length`` does), so a huge answer is never downloaded. The
whole body must also arrive within ``timeout_s``: the client's own timeout is per read, and a
server dripping a byte a second would otherwise hold a call for days.

The cap counts bytes on the wire, so the client asks for an uncompressed answer and refuses a
compressed one: a gzip body of 50 kB can inflate to gigabytes. Redirects are not followed, so a
server on this machine cannot forward frames of children to another host.
"""

from __future__ import annotations

import time
from typing import Iterator

import httpx2

from anonymizer.audit.adapters.base import AdapterError, AnswerTooLargeError, TransientAdapterError

# What the JSON around an answer's text may add: ids, roles, usage counts, safety ratings.
_ENVELOPE_BYTES = 64 * 1024
# JSON writes one byte of UTF-8 text as at most 6 bytes (a control byte as \u00XX; a 2-byte
# character as one 6-byte escape; a 4-byte one as a 12-byte surrogate pair).
_ESCAPE_FACTOR = 6


def body_limit(max_answer_bytes: int) -> int:
    """Most bytes of HTTP body that can carry an answer of ``max_answer_bytes`` of text."""
    return _ESCAPE_FACTOR * max_answer_bytes + _ENVELOPE_BYTES


class _CappedStream(httpx2.SyncByteStream):
    def __init__(self, inner: httpx2.SyncByteStream, adapter: str, limit: int, deadline: float, timeout_s: float):
        self.inner = inner
        self.adapter = adapter
        self.limit = limit
        self.deadline = deadline
        self.timeout_s = timeout_s

    def __iter__(self) -> Iterator[bytes]:
        received = 0
        for chunk in self.inner:
            received += len(chunk)
            if received > self.limit:
                raise AnswerTooLargeError(self.adapter, f"the server's answer passed {self.limit} bytes; reading stopped there")
            if time.monotonic() > self.deadline:
                raise TransientAdapterError(self.adapter, f"the answer did not arrive within {self.timeout_s:g} s")
            yield chunk

    def close(self) -> None:
        self.inner.close()


class _CappedTransport(httpx2.BaseTransport):
    def __init__(self, adapter: str, limit: int, timeout_s: float):
        self.inner = httpx2.HTTPTransport()
        self.adapter = adapter
        self.limit = limit
        self.timeout_s = timeout_s

    def handle_request(self, request: httpx2.Request) -> httpx2.Response:
        deadline = time.monotonic() + self.timeout_s
        request.headers["Accept-Encoding"] = "identity"
        response = self.inner.handle_request(request)
        encoding = response.headers.get("Content-Encoding", "identity").strip().lower()
        declared = response.headers.get("Content-Length", "")
        problem = None
        if encoding not in ("", "identity"):
            problem = AdapterError(self.adapter, f"the server sent a compressed answer ({encoding}) although asked for none")
        elif declared.isdigit() and int(declared) > self.limit:
            problem = AnswerTooLargeError(self.adapter, f"the server announced {declared} bytes, more than the {self.limit} accepted")
        if problem is not None:
            response.close()
            raise problem
        return httpx2.Response(
            response.status_code,
            headers=response.headers,
            stream=_CappedStream(response.stream, self.adapter, self.limit, deadline, self.timeout_s),
            extensions=response.extensions,
            request=request,
        )

    def close(self) -> None:
        self.inner.close()


def capped_client(adapter: str, timeout_s: float, max_answer_bytes: int) -> httpx2.Client:
    """An HTTP client whose answers are at most :func:`body_limit` bytes and arrive within ``timeout_s``."""
    return httpx2.Client(
        transport=_CappedTransport(adapter, body_limit(max_answer_bytes), timeout_s),
        timeout=timeout_s,
        follow_redirects=False,
    )
