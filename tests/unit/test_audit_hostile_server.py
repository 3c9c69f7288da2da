"""The audit against a hostile or broken model server on 127.0.0.1: garbage JSON, huge, compressed,
dripping and redirecting answers. Each fails its call (retried where a retry may help) and the
audit finishes with the failure in its report; no answer is read past its cap."""

from __future__ import annotations

import gzip
import json
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import pytest

from anonymizer.audit.action import ActionClip, measure_action_preservation
from anonymizer.audit.adapters import (
    AdapterError,
    CallPolicy,
    FunctionDescriber,
    ReliableDescriber,
    ReliableJudge,
    ResponseCache,
    load_describer,
)
from anonymizer.audit.adapters.base import AnswerTooLargeError
from anonymizer.audit.adapters.conformance import PROMPT, WAVE
from anonymizer.audit.adapters.fake import OverlapJudge
from anonymizer.audit.adapters.http import body_limit
from anonymizer.audit.config import AdapterConfig
from anonymizer.audit.html import render_html
from anonymizer.audit.records import PrivacyAudit
from anonymizer.audit.report import build_full_report
from anonymizer.audit.review import reliable_adapters
from anonymizer.pipeline.config import PipelineConfig

GARBAGE = b'{"choices": [{"message": {"content": "The figure wa'  # a body cut off mid-answer
HUGE_BYTES = 50 * 2**20


def _answer(protocol: str, text: str) -> bytes:
    if protocol == "openai":
        return json.dumps({"id": "x", "object": "chat.completion", "created": 0, "model": "m",
                           "choices": [{"index": 0, "message": {"role": "assistant", "content": text}, "finish_reason": "stop"}]}).encode()
    return json.dumps({"candidates": [{"content": {"role": "model", "parts": [{"text": text}]}, "finishReason": "STOP", "index": 0}]}).encode()


class HostileServer:
    """Answers each POST with the next scripted behaviour (the last one repeats)."""

    def __init__(self, script: list[str], text: str = WAVE):
        self.script = list(script)
        self.text = text
        self.requests: list[dict] = []
        self.sent: list[int] = []  # body bytes written per answer before the client hung up
        self.redirect_to = ""
        self._lock = threading.Lock()
        server = self

        class Handler(BaseHTTPRequestHandler):
            def log_message(self, *args):
                pass

            def do_POST(self):
                self.rfile.read(int(self.headers["Content-Length"]))
                protocol = "openai" if self.path.endswith("/chat/completions") else "gemini"
                with server._lock:
                    server.requests.append({"path": self.path, "headers": {k.lower(): v for k, v in self.headers.items()}})
                    kind = server.script.pop(0) if len(server.script) > 1 else server.script[0]
                sent = 0
                try:
                    if kind == "garbage":
                        sent = self._send(GARBAGE)
                    elif kind == "ok":
                        sent = self._send(_answer(protocol, server.text))
                    elif kind == "gzip":
                        sent = self._send(gzip.compress(_answer(protocol, server.text)), {"Content-Encoding": "gzip"})
                    elif kind == "redirect":
                        self.send_response(307)
                        self.send_header("Location", server.redirect_to + self.path)
                        self.send_header("Content-Length", "0")
                        self.end_headers()
                    elif kind in ("huge", "huge-declared", "drip"):
                        sent = self._stream(protocol, kind)
                finally:
                    with server._lock:
                        server.sent.append(sent)

            def _send(self, data: bytes, headers: dict | None = None) -> int:
                self.send_response(200)
                self.send_header("Content-Type", "application/json")
                self.send_header("Content-Length", str(len(data)))
                for key, value in (headers or {}).items():
                    self.send_header(key, value)
                self.end_headers()
                self.wfile.write(data)
                return len(data)

            def _stream(self, protocol: str, kind: str) -> int:
                # A valid answer whose text is 50 MB of "x", written in pieces until the client leaves.
                head, tail = _answer(protocol, "\0").split(b"\\u0000")
                self.send_response(200)
                self.send_header("Content-Type", "application/json")
                if kind == "huge-declared":
                    self.send_header("Content-Length", str(len(head) + HUGE_BYTES + len(tail)))
                self.end_headers()
                sent = 0
                try:
                    if kind == "drip":
                        self.wfile.write(head)
                        sent = len(head)
                        for _ in range(600):
                            self.wfile.write(b"x")
                            self.wfile.flush()
                            sent += 1
                            time.sleep(0.05)
                        return sent
                    self.wfile.write(head)
                    sent = len(head)
                    piece = b"x" * 2**16
                    while sent < HUGE_BYTES:
                        self.wfile.write(piece)
                        sent += len(piece)
                    self.wfile.write(tail)
                except (BrokenPipeError, ConnectionResetError):
                    pass
                return sent

        self.httpd = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.url = f"http://127.0.0.1:{self.httpd.server_address[1]}"
        threading.Thread(target=self.httpd.serve_forever, daemon=True).start()

    def close(self):
        self.httpd.shutdown()
        self.httpd.server_close()


@pytest.fixture
def hostile():
    servers = []

    def make(script, text=WAVE):
        servers.append(HostileServer(script, text))
        return servers[-1]

    yield make
    for server in servers:
        server.close()


def _config(adapter: str, url: str, **kw) -> AdapterConfig:
    base = f"{url}/v1" if adapter == "openai-chat" else url
    return AdapterConfig(adapter=adapter, model="local", base_url=base, timeout_s=kw.pop("timeout_s", 10), **kw)


ADAPTERS = ["openai-chat", "gemini"]


def _clips() -> list[ActionClip]:
    actions = [("c1", "wave", "P1"), ("c2", "walk", "P1"), ("c3", "wave", "P2"), ("c4", "walk", "P2")]
    return [ActionClip(c, f"s{c}", a, p, [f"{c}-original".encode()], [f"{c}-mesh".encode()]) for c, a, p in actions]


def _report(action):
    privacy = PrivacyAudit(scanned_files=0, scanned_bytes=0, findings=[], audio_streams_in_outputs=0, passed=True)
    return build_full_report(PipelineConfig(), [], 0, privacy, action, None, {})


# --- garbage JSON ----------------------------------------------------------------------------------


@pytest.mark.parametrize("adapter", ADAPTERS)
def test_garbage_json_is_retried_then_reported_and_the_audit_finishes(adapter, hostile):
    server = hostile(["garbage"])
    config = PipelineConfig().audit.action.model_copy(update={"repeats": 2, "bootstrap_samples": 200})
    describer = ReliableDescriber(load_describer(_config(adapter, server.url)), CallPolicy(retries=1), sleep=lambda s: None)
    result = measure_action_preservation(_clips(), describer, ReliableJudge(OverlapJudge(), CallPolicy()), config)
    # 4 clips x (2 originals + 1 mesh) descriptions, each tried twice.
    assert len(server.requests) == 12 * 2
    assert not result.complete and len(result.failures) == 12
    assert all("gave up after 2 attempt(s)" in f.problem and "not valid JSON" in f.problem for f in result.failures)
    report = _report(result)
    assert "action preservation: 12 failed call(s)" in report.missing and not report.passed
    assert "not valid JSON" in render_html(report, {})


@pytest.mark.parametrize("adapter", ADAPTERS)
def test_a_garbled_answer_followed_by_a_good_one_succeeds_on_retry(adapter, hostile):
    server = hostile(["garbage", "ok"])
    reliable = ReliableDescriber(load_describer(_config(adapter, server.url)), CallPolicy(retries=2), sleep=lambda s: None)
    assert reliable.describe([b"frame"], PROMPT) == WAVE
    assert reliable.calls == 2


# --- answer sizes --------------------------------------------------------------------------------------


@pytest.mark.parametrize("adapter", ADAPTERS)
@pytest.mark.parametrize("kind", ["huge", "huge-declared"])
def test_a_50_mb_answer_is_refused_while_it_is_read(adapter, kind, hostile, tmp_path):
    server = hostile([kind])
    cache = ResponseCache(tmp_path / "cache")
    reliable = ReliableDescriber(load_describer(_config(adapter, server.url)), CallPolicy(retries=3), cache, sleep=lambda s: None)
    started = time.perf_counter()
    with pytest.raises(AnswerTooLargeError):
        reliable.describe([b"frame"], PROMPT)
    assert time.perf_counter() - started < 10
    assert len(server.requests) == 1  # refused for good, not retried
    deadline = time.time() + 5
    while not server.sent and time.time() < deadline:
        time.sleep(0.05)
    # The client stopped reading at its cap (~450 kB); only socket buffers took more from the server.
    assert server.sent[0] < 8 * 2**20, server.sent
    assert cache.entries == 0 and not list((tmp_path / "cache").rglob("*.json"))


@pytest.mark.parametrize("adapter", ADAPTERS)
def test_the_answer_cap_is_the_configured_one(adapter, hostile):
    long, short = "w" * 3000, "w" * 1500
    server = hostile(["ok"], text=long)
    describer = load_describer(_config(adapter, server.url, max_answer_bytes=2048))
    with pytest.raises(AnswerTooLargeError, match="max_answer_bytes = 2048"):
        describer.describe([b"frame"], PROMPT)
    server.text = short
    assert describer.describe([b"frame"], PROMPT) == short
    assert len(load_describer(_config(adapter, server.url)).describe([b"frame"], PROMPT)) == 1500
    server.text = long
    assert load_describer(_config(adapter, server.url)).describe([b"frame"], PROMPT) == long  # the default cap is 64 KiB


def test_the_wire_cap_leaves_room_for_escaped_text():
    # Every byte of text may become a 6-byte escape, plus the envelope; never the 50 MB of the issue.
    assert body_limit(64 * 1024) == 6 * 64 * 1024 + 64 * 1024 < 2**20


def test_any_adapter_answer_over_the_cap_is_refused_before_it_is_cached(tmp_path):
    cache = ResponseCache(tmp_path)
    reliable = ReliableDescriber(FunctionDescriber(lambda frames, prompt: "y" * 70_000), CallPolicy(retries=0), cache)
    with pytest.raises(AnswerTooLargeError):
        reliable.describe([b"frame"], PROMPT)
    assert cache.entries == 0


@pytest.mark.parametrize("adapter", ADAPTERS)
def test_huge_answers_through_the_audit_leave_the_cache_within_its_bound(adapter, hostile, tmp_path):
    server = hostile(["huge"])
    pipeline = PipelineConfig()
    action = pipeline.audit.action.model_copy(
        update={"describer": _config(adapter, server.url, retries=0), "repeats": 2, "bootstrap_samples": 200, "cache_max_bytes": 2**20}
    )
    pipeline = pipeline.model_copy(update={"audit": pipeline.audit.model_copy(update={"action": action})})
    describer, judge = reliable_adapters(pipeline, tmp_path / "out-cache", judge=OverlapJudge(), private_cache_dir=tmp_path / "private-cache")
    result = measure_action_preservation(_clips(), describer, judge, action)
    assert len(result.failures) == 12 and all("reading stopped" in f.problem for f in result.failures)
    assert describer.cache.bytes == describer.private_cache.bytes == 0
    assert "action preservation: 12 failed call(s)" in _report(result).missing


# --- other hostile answers -------------------------------------------------------------------------------


@pytest.mark.parametrize("adapter", ADAPTERS)
def test_a_compressed_answer_is_refused_and_none_was_asked_for(adapter, hostile):
    server = hostile(["gzip"])
    with pytest.raises(AdapterError, match="compressed"):
        load_describer(_config(adapter, server.url)).describe([b"frame"], PROMPT)
    assert server.requests[0]["headers"]["accept-encoding"] == "identity"


@pytest.mark.parametrize("adapter", ADAPTERS)
def test_a_server_dripping_its_answer_is_cut_off_at_the_timeout(adapter, hostile):
    server = hostile(["drip"])
    reliable = ReliableDescriber(load_describer(_config(adapter, server.url, timeout_s=1.0)), CallPolicy(retries=0), sleep=lambda s: None)
    started = time.perf_counter()
    with pytest.raises(AdapterError, match="did not arrive within 1 s"):
        reliable.describe([b"frame"], PROMPT)
    assert time.perf_counter() - started < 3.0  # each byte came within the read timeout; the whole did not


@pytest.mark.parametrize("adapter", ADAPTERS)
def test_a_redirect_is_not_followed(adapter, hostile):
    server, elsewhere = hostile(["redirect"]), hostile(["ok"])
    server.redirect_to = elsewhere.url
    with pytest.raises(AdapterError):
        load_describer(_config(adapter, server.url)).describe([b"frame"], PROMPT)
    assert elsewhere.requests == []
