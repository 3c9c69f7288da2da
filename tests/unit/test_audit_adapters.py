"""Model adapters: conformance of every adapter, the HTTP ones against local servers that speak
the real wire protocols, and retries, timeouts, the concurrency limit and the response cache."""

from __future__ import annotations

import base64
import json
import re
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import pytest

from anonymizer.audit.adapters import (
    AdapterError,
    CallPolicy,
    FunctionDescriber,
    FunctionJudge,
    Judgement,
    MotionDescriber,
    OverlapJudge,
    ReliableDescriber,
    ReliableJudge,
    ResponseCache,
    TransientAdapterError,
    load_describer,
    load_judge,
)
from anonymizer.audit.adapters.base import is_loopback, parse_judgement
from anonymizer.audit.adapters.conformance import (
    JUDGE_PROMPT,
    PROMPT,
    WALK,
    WAVE,
    DescriberConformance,
    JudgeConformance,
    moving_block_frames,
)
from anonymizer.audit.adapters.fake import content_words
from anonymizer.audit.adapters.registry import DESCRIBER_GROUP, available
from anonymizer.audit.config import AdapterConfig
from anonymizer.core.errors import ConfigError


# --- a local model server speaking the OpenAI chat-completions and Gemini generateContent protocols


def _overlap_answer(user_text: str) -> str:
    match = re.search(r"Description 1:\n(.*)\n\nDescription 2:\n(.*)", user_text, flags=re.DOTALL)
    if not match:
        return "I cannot tell."
    a, b = content_words(match.group(1)), content_words(match.group(2))
    score = 100.0 * len(a & b) / max(len(a | b), 1)
    return f'Here is my answer: {{"similarity": {score:.1f}, "rationale": "{len(a & b)} words in common"}}'


class ModelServer:
    """Answers like a model would, from the request's content: a describer reply names how many
    images it received; a judge reply scores word overlap. Failures and delays are scripted."""

    def __init__(self):
        self.requests: list[dict] = []
        self.statuses: list[int] = []  # statuses to answer next, in order, before answering normally
        self.delay_s = 0.0
        self.in_flight = 0
        self.max_in_flight = 0
        self._lock = threading.Lock()
        server = self

        class Handler(BaseHTTPRequestHandler):
            def log_message(self, *args):
                pass

            def do_POST(self):
                body = json.loads(self.rfile.read(int(self.headers["Content-Length"])))
                with server._lock:
                    server.requests.append({"path": self.path, "body": body, "headers": {k.lower(): v for k, v in self.headers.items()}})
                    server.in_flight += 1
                    server.max_in_flight = max(server.max_in_flight, server.in_flight)
                    status = server.statuses.pop(0) if server.statuses else 200
                try:
                    if server.delay_s:
                        time.sleep(server.delay_s)
                    if status != 200:
                        self._send(status, {"error": {"code": status, "message": "scripted failure", "status": "UNAVAILABLE"}})
                    elif self.path.endswith("/chat/completions"):
                        self._send(200, server.openai_reply(body))
                    elif ":generateContent" in self.path:
                        self._send(200, server.gemini_reply(body))
                    else:
                        self._send(404, {"error": {"message": "no such endpoint"}})
                finally:
                    with server._lock:
                        server.in_flight -= 1

            def _send(self, status, payload):
                data = json.dumps(payload).encode()
                self.send_response(status)
                self.send_header("Content-Type", "application/json")
                self.send_header("Content-Length", str(len(data)))
                self.end_headers()
                self.wfile.write(data)

        self.httpd = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.url = f"http://127.0.0.1:{self.httpd.server_address[1]}"
        self.thread = threading.Thread(target=self.httpd.serve_forever, daemon=True)
        self.thread.start()

    def openai_reply(self, body):
        content = body["messages"][-1]["content"]
        if isinstance(content, list):
            images = [p for p in content if p["type"] == "image_url"]
            for image in images:
                assert image["image_url"]["url"].startswith("data:image/jpeg;base64,")
                base64.b64decode(image["image_url"]["url"].split(",", 1)[1], validate=True)
            text = f"The figure moves across {len(images)} frames, stepping to the right."
        else:
            text = _overlap_answer(content)
        return {
            "id": "chatcmpl-local",
            "object": "chat.completion",
            "created": 0,
            "model": body["model"],
            "choices": [{"index": 0, "message": {"role": "assistant", "content": text}, "finish_reason": "stop"}],
            "usage": {"prompt_tokens": 1, "completion_tokens": 1, "total_tokens": 2},
        }

    def gemini_reply(self, body):
        parts = body["contents"][0]["parts"] if isinstance(body["contents"], list) else body["contents"]["parts"]
        images = [p for p in parts if "inlineData" in p or "inline_data" in p]
        if images:
            text = f"The figure moves across {len(images)} frames, stepping to the right."
        else:
            text = _overlap_answer("".join(p.get("text", "") for p in parts))
        return {
            "candidates": [{"content": {"role": "model", "parts": [{"text": text}]}, "finishReason": "STOP", "index": 0}],
            "usageMetadata": {"promptTokenCount": 1, "candidatesTokenCount": 1, "totalTokenCount": 2},
        }

    def close(self):
        self.httpd.shutdown()
        self.httpd.server_close()


@pytest.fixture
def server():
    srv = ModelServer()
    yield srv
    srv.close()


def openai_config(url, **kw):
    return AdapterConfig(adapter="openai-chat", model="qwen2.5-vl-local", base_url=f"{url}/v1", timeout_s=5, **kw)


def gemini_config(url, **kw):
    return AdapterConfig(adapter="gemini", model="gemini-local", base_url=url, timeout_s=5, **kw)


# --- conformance ------------------------------------------------------------------------------


class TestMotionDescriber(DescriberConformance):
    def make_describer(self):
        return load_describer(AdapterConfig(adapter="fake-motion"))


class TestFunctionDescriber(DescriberConformance):
    def make_describer(self):
        return FunctionDescriber(lambda frames, prompt: f"{len(frames)} frames seen")


class TestOpenAIChatDescriber(DescriberConformance):
    @pytest.fixture(autouse=True)
    def _server(self, server):
        self.server = server

    def make_describer(self):
        return load_describer(openai_config(self.server.url))


class TestGeminiDescriber(DescriberConformance):
    @pytest.fixture(autouse=True)
    def _server(self, server):
        self.server = server

    def make_describer(self):
        return load_describer(gemini_config(self.server.url))


class TestOverlapJudge(JudgeConformance):
    def make_judge(self):
        return load_judge(AdapterConfig(adapter="fake-overlap"))


class TestOpenAIChatJudge(JudgeConformance):
    @pytest.fixture(autouse=True)
    def _server(self, server):
        self.server = server

    def make_judge(self):
        return load_judge(openai_config(self.server.url))


class TestGeminiJudge(JudgeConformance):
    @pytest.fixture(autouse=True)
    def _server(self, server):
        self.server = server

    def make_judge(self):
        return load_judge(gemini_config(self.server.url))


class TestEmbeddingJudge(JudgeConformance):
    def make_judge(self):
        return load_judge(AdapterConfig(adapter="embedding-minilm"))

    def test_scores_paired_and_unrelated_action_descriptions_apart(self):
        judge = self.make_judge()
        paired = judge.judge(
            "A child raises the right arm and waves the hand side to side.", "The figure lifts its right arm and waves.", JUDGE_PROMPT
        ).similarity_pct
        unrelated = judge.judge(
            "A child raises the right arm and waves the hand side to side.", "A person walks across the room from left to right.", JUDGE_PROMPT
        ).similarity_pct
        # Measured here: 67 and 25 (the brief's check found 75 and 33 on its own pair).
        assert paired > 55 and unrelated < 40


# --- what goes over the wire --------------------------------------------------------------------


def test_openai_describer_sends_every_frame_as_a_jpeg_data_url(server):
    text = load_describer(openai_config(server.url)).describe(moving_block_frames(3), PROMPT)
    assert "3 frames" in text
    (request,) = server.requests
    assert request["path"] == "/v1/chat/completions"
    body = request["body"]
    assert body["model"] == "qwen2.5-vl-local"
    parts = body["messages"][0]["content"]
    assert parts[0] == {"type": "text", "text": PROMPT}
    assert [p["type"] for p in parts[1:]] == ["image_url"] * 3


def test_openai_judge_puts_the_prompt_first_and_parses_the_json_answer(server):
    result = load_judge(openai_config(server.url)).judge(WAVE, WAVE, JUDGE_PROMPT)
    assert result.similarity_pct == 100.0 and "words in common" in result.rationale
    body = server.requests[0]["body"]
    assert body["messages"][0]["role"] == "system" and body["messages"][0]["content"].startswith(JUDGE_PROMPT)


def test_gemini_describer_sends_inline_jpegs_to_generate_content(server):
    text = load_describer(gemini_config(server.url)).describe(moving_block_frames(2), PROMPT)
    assert "2 frames" in text
    (request,) = server.requests
    assert request["path"].endswith("/models/gemini-local:generateContent")
    assert request["headers"].get("x-goog-api-key")


def test_api_key_comes_from_the_configured_variable(server, monkeypatch):
    monkeypatch.setenv("LAB_VLM_KEY", "sk-local-123")
    load_describer(openai_config(server.url, api_key_env="LAB_VLM_KEY")).describe(moving_block_frames(1), PROMPT)
    assert server.requests[0]["headers"]["authorization"] == "Bearer sk-local-123"


# --- remote calls are refused unless allowed ----------------------------------------------------


@pytest.mark.parametrize("adapter", ["openai-chat", "gemini"])
def test_remote_hosts_are_refused_by_default(adapter, monkeypatch):
    monkeypatch.setenv("SOME_KEY", "x")
    config = AdapterConfig(adapter=adapter, base_url="https://api.example.com/v1", api_key_env="SOME_KEY")
    with pytest.raises(AdapterError, match="allow_remote"):
        load_describer(config)


def test_loopback_detection():
    assert is_loopback("http://127.0.0.1:8000/v1") and is_loopback("http://localhost:11434") and is_loopback("http://[::1]:80")
    assert not is_loopback("https://api.openai.com/v1") and not is_loopback(None) and not is_loopback("http://10.0.0.2")


def test_tests_cannot_reach_the_network_even_when_remote_calls_are_allowed(monkeypatch):
    monkeypatch.setenv("SOME_KEY", "x")
    config = AdapterConfig(adapter="openai-chat", base_url="http://192.0.2.10/v1", api_key_env="SOME_KEY", allow_remote=True, retries=0, timeout_s=2)
    reliable = ReliableDescriber(load_describer(config), CallPolicy(retries=0), sleep=lambda s: None)
    with pytest.raises(RuntimeError, match="may not reach the network"):
        reliable.describe(moving_block_frames(1), PROMPT)


# --- retries, timeouts, concurrency ---------------------------------------------------------------


def test_server_errors_are_retried_with_growing_backoff(server):
    server.statuses = [500, 429]
    delays: list[float] = []
    reliable = ReliableDescriber(load_describer(openai_config(server.url)), CallPolicy(retries=3, backoff_s=0.5), sleep=delays.append)
    assert "1 frames" in reliable.describe(moving_block_frames(1), PROMPT)
    assert len(server.requests) == 3 and reliable.calls == 3
    assert len(delays) == 2 and 0.25 <= delays[0] <= 0.75 and 0.5 <= delays[1] <= 1.5


def test_a_refused_request_is_not_retried(server):
    server.statuses = [401]
    reliable = ReliableJudge(load_judge(openai_config(server.url)), CallPolicy(retries=3), sleep=lambda s: None)
    with pytest.raises(AdapterError, match="401"):
        reliable.judge(WAVE, WALK, JUDGE_PROMPT)
    assert len(server.requests) == 1


def test_a_slow_server_times_out_and_the_caller_gives_up(server):
    server.delay_s = 1.5
    config = openai_config(server.url).model_copy(update={"timeout_s": 0.3})
    reliable = ReliableDescriber(load_describer(config), CallPolicy(retries=1), sleep=lambda s: None)
    started = time.perf_counter()
    with pytest.raises(AdapterError, match="gave up after 2 attempt"):
        reliable.describe(moving_block_frames(1), PROMPT)
    assert time.perf_counter() - started < 3.0


def test_gemini_server_errors_are_transient(server):
    server.statuses = [503]
    reliable = ReliableJudge(load_judge(gemini_config(server.url)), CallPolicy(retries=1), sleep=lambda s: None)
    assert reliable.judge(WAVE, WAVE, JUDGE_PROMPT).similarity_pct == 100.0
    assert len(server.requests) == 2


def test_no_more_calls_in_flight_than_the_limit(server):
    server.delay_s = 0.2
    reliable = ReliableDescriber(load_describer(openai_config(server.url)), CallPolicy(retries=0, max_concurrency=2))
    frames = moving_block_frames(1)
    with ThreadPoolExecutor(max_workers=6) as pool:
        list(pool.map(lambda i: reliable.describe(frames, f"{PROMPT} {i}"), range(6)))
    assert len(server.requests) == 6
    assert server.max_in_flight == 2


# --- the response cache ------------------------------------------------------------------------------


def test_cache_key_changes_with_adapter_model_prompt_and_frames():
    frames = moving_block_frames(2)
    base = ResponseCache.key("describe", "a", "m", "p", frames, {})
    assert ResponseCache.key("describe", "a", "m", "p", frames, {}) == base
    assert ResponseCache.key("describe", "b", "m", "p", frames, {}) != base
    assert ResponseCache.key("describe", "a", "m2", "p", frames, {}) != base
    assert ResponseCache.key("describe", "a", "m", "p2", frames, {}) != base
    assert ResponseCache.key("describe", "a", "m", "p", frames[:1], {}) != base


def test_a_rerun_through_the_cache_costs_no_call(server, tmp_path):
    frames = moving_block_frames(2)
    for expected_calls in (1, 0):
        reliable = ReliableDescriber(load_describer(openai_config(server.url)), CallPolicy(), ResponseCache(tmp_path))
        reliable.describe(frames, PROMPT)
        assert reliable.calls == expected_calls
    assert len(server.requests) == 1


def test_a_failed_call_is_not_cached(tmp_path):
    answers = iter([TransientAdapterError("scripted", "down"), "A figure waves."])

    def flaky(frames, prompt):
        answer = next(answers)
        if isinstance(answer, Exception):
            raise answer
        return answer

    cache = ResponseCache(tmp_path)
    with pytest.raises(AdapterError):
        ReliableDescriber(FunctionDescriber(flaky), CallPolicy(retries=0), cache).describe(moving_block_frames(1), PROMPT)
    assert ReliableDescriber(FunctionDescriber(flaky), CallPolicy(retries=0), cache).describe(moving_block_frames(1), PROMPT) == "A figure waves."


# --- answers and the registry ----------------------------------------------------------------------


def test_judge_answers_are_parsed_strictly():
    assert parse_judgement("x", '```json\n{"similarity": 72, "rationale": "both wave"}\n```') == Judgement(72.0, "both wave")
    assert parse_judgement("x", "They are about 40% similar.").similarity_pct == 40.0
    for bad in ("very similar", '{"similarity": 140}', "between 30% and 50%"):
        with pytest.raises(AdapterError):
            parse_judgement("x", bad)


def test_fake_describer_tells_walking_from_waving():
    import numpy as np

    from anonymizer.audit.adapters.base import encode_jpeg

    def frames(kind):
        out = []
        for t in range(6):
            image = np.full((120, 160, 3), 235, dtype=np.uint8)
            x = 30 + (15 * t if kind == "walk" else t % 2)  # a waving child sways a little
            image[40:110, x : x + 16] = (70, 90, 150)  # body
            if kind == "wave":
                image[20 : 40, x + 18 + 8 * (t % 2) : x + 26 + 8 * (t % 2)] = (70, 90, 150)  # raised arm, waving
            out.append(encode_jpeg(image, 512))
        return out

    describer = MotionDescriber()
    walk, wave = describer.describe(frames("walk"), PROMPT), describer.describe(frames("wave"), PROMPT)
    assert "walks across" in walk and "wave" in wave
    assert describer.describe(frames("walk"), PROMPT) == walk


def test_unknown_adapter_names_the_available_ones():
    with pytest.raises(ConfigError, match="fake-motion"):
        load_describer(AdapterConfig(adapter="no-such-model"))


def test_a_lab_adapter_registers_through_an_entry_point(tmp_path, monkeypatch):
    package = tmp_path / "lab_vlm.py"
    package.write_text(
        "class LabDescriber:\n"
        "    name = 'lab-vlm'\n"
        "    def __init__(self, config):\n"
        "        self.model = config.model or 'lab-model'\n"
        "    def describe(self, frames, prompt):\n"
        "        return f'lab saw {len(frames)} frames'\n"
    )
    dist = tmp_path / "lab_vlm-0.1.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: lab-vlm\nVersion: 0.1\n")
    (dist / "entry_points.txt").write_text(f"[{DESCRIBER_GROUP}]\nlab-vlm = lab_vlm:LabDescriber\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    assert "lab-vlm" in available(DESCRIBER_GROUP)
    describer = load_describer(AdapterConfig(adapter="lab-vlm"))
    assert describer.describe(moving_block_frames(2), PROMPT) == "lab saw 2 frames"
    monkeypatch.delitem(sys.modules, "lab_vlm", raising=False)


def test_an_object_without_the_interface_is_refused(tmp_path, monkeypatch):
    (tmp_path / "bad_judge.py").write_text("class Bad:\n    def __init__(self, config):\n        pass\n")
    dist = tmp_path / "bad_judge-0.1.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: bad-judge\nVersion: 0.1\n")
    (dist / "entry_points.txt").write_text("[anonymizer.judges]\nbad = bad_judge:Bad\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    with pytest.raises(AdapterError, match="Judge interface"):
        load_judge(AdapterConfig(adapter="bad"))


def test_function_adapters_follow_the_interfaces():
    judge = FunctionJudge(lambda a, b, p: Judgement(50.0, "half"))
    assert ReliableJudge(judge, CallPolicy()).judge("a", "b", "p") == Judgement(50.0, "half")
    assert OverlapJudge().judge(WAVE, WAVE, JUDGE_PROMPT).similarity_pct == 100.0
