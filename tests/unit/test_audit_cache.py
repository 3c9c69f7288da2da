"""The audit's response caches: bounded in entries and bytes (least recently used go first), the
old layout removed, and what was said about the original videos kept in the private folder."""

from __future__ import annotations

import json
import os
import threading
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

from anonymizer.audit.action import ActionClip, measure_action_preservation
from anonymizer.audit.adapters import (
    CallPolicy,
    FunctionDescriber,
    FunctionJudge,
    Judgement,
    ReliableDescriber,
    ReliableJudge,
    ResponseCache,
)
from anonymizer.audit.adapters.calls import CACHE_VERSION
from anonymizer.audit.adapters.fake import OverlapJudge
from anonymizer.audit.config import AdapterConfig
from anonymizer.audit.review import reliable_adapters
from anonymizer.pipeline.config import PipelineConfig


def _files(folder: Path) -> list[Path]:
    return sorted(folder.rglob("*.json"))


def _disk_bytes(folder: Path) -> int:
    return sum(p.stat().st_size for p in _files(folder))


def _key(n: int) -> str:
    return ResponseCache.key("describe", "a", "m", f"prompt {n}", [b"frame"], {})


# --- bounds --------------------------------------------------------------------------------------------


def test_the_cache_keeps_at_most_its_entries_and_drops_the_least_recently_used(tmp_path):
    cache = ResponseCache(tmp_path, max_entries=3)
    for n in range(3):
        cache.put(_key(n), {"text": f"answer {n}"})
    assert cache.get(_key(0)) == {"text": "answer 0"}  # used again: now the most recent
    cache.put(_key(3), {"text": "answer 3"})
    cache.put(_key(4), {"text": "answer 4"})
    assert cache.entries == 3 and len(_files(tmp_path)) == 3
    assert cache.get(_key(1)) is None and cache.get(_key(2)) is None
    assert [cache.get(_key(n))["text"] for n in (0, 3, 4)] == ["answer 0", "answer 3", "answer 4"]


def test_the_cache_keeps_at_most_its_bytes(tmp_path):
    cache = ResponseCache(tmp_path, max_bytes=10_000)
    for n in range(20):
        cache.put(_key(n), {"text": "z" * 3000})
        assert cache.bytes <= 10_000 and _disk_bytes(tmp_path) == cache.bytes
    assert cache.entries == 3 and cache.get(_key(19)) is not None and cache.get(_key(0)) is None


def test_a_response_larger_than_the_whole_cache_is_not_kept(tmp_path):
    cache = ResponseCache(tmp_path, max_bytes=1000)
    cache.put(_key(0), {"text": "z" * 2000})
    assert cache.entries == 0 and _files(tmp_path) == []


def test_a_reopened_cache_counts_what_is_on_disk(tmp_path):
    first = ResponseCache(tmp_path)
    for n in range(6):
        first.put(_key(n), {"text": f"answer {n}"})
        os.utime(first._path(_key(n)), (1000 + n, 1000 + n))  # written in this order
    again = ResponseCache(tmp_path, max_entries=4)
    assert again.entries == 4 and len(_files(tmp_path)) == 4
    assert again.get(_key(0)) is None and again.get(_key(5)) is not None


def test_entries_of_the_earlier_layout_are_removed_and_nothing_else(tmp_path):
    old = tmp_path / "ab" / ("ab" + "0" * 62 + ".json")
    old.parent.mkdir()
    old.write_text('{"text": "A child in a red shirt waves in a kitchen."}')
    keep = [tmp_path / "notes.json", tmp_path / "cd" / "not-a-key.json"]
    for path in keep:
        path.parent.mkdir(exist_ok=True)
        path.write_text("{}")
    cache = ResponseCache(tmp_path)
    cache.put(_key(0), {"text": "new"})
    assert not old.exists() and not old.parent.exists()
    assert all(p.exists() for p in keep)
    assert cache._path(_key(0)).parent.parent == tmp_path / f"v{CACHE_VERSION}"


def test_the_bounds_come_from_the_audit_config(tmp_path):
    action = PipelineConfig().audit.action.model_copy(update={"cache_max_entries": 7, "cache_max_bytes": 2**21})
    config = PipelineConfig().model_copy(update={"audit": PipelineConfig().audit.model_copy(update={"action": action})})
    describer, judge = reliable_adapters(config, tmp_path / "a", FunctionDescriber(lambda f, p: "x"), FunctionJudge(lambda a, b, p: Judgement(1, "")), tmp_path / "b")
    for cache in (describer.cache, describer.private_cache, judge.cache, judge.private_cache):
        assert (cache.max_entries, cache.max_bytes) == (7, 2**21)
    assert PipelineConfig().audit.action.cache_max_bytes == 64 * 2**20


def test_answers_from_a_server_near_the_cap_keep_the_cache_under_its_bound(tmp_path):
    """60 kB answers (under the 64 KiB cap) for 30 distinct calls: 1.8 MB asked to be cached, 1 MiB kept."""

    class Handler(BaseHTTPRequestHandler):
        def log_message(self, *args):
            pass

        def do_POST(self):
            self.rfile.read(int(self.headers["Content-Length"]))
            data = json.dumps({"id": "x", "object": "chat.completion", "created": 0, "model": "m",
                               "choices": [{"index": 0, "message": {"role": "assistant", "content": "q" * 60_000}, "finish_reason": "stop"}]}).encode()
            self.send_response(200)
            self.send_header("Content-Type", "application/json")
            self.send_header("Content-Length", str(len(data)))
            self.end_headers()
            self.wfile.write(data)

    httpd = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
    threading.Thread(target=httpd.serve_forever, daemon=True).start()
    try:
        url = f"http://127.0.0.1:{httpd.server_address[1]}/v1"
        base = PipelineConfig()
        action = base.audit.action.model_copy(
            update={"describer": AdapterConfig(adapter="openai-chat", base_url=url, timeout_s=10), "cache_max_bytes": 2**20}
        )
        config = base.model_copy(update={"audit": base.audit.model_copy(update={"action": action})})
        describer, _ = reliable_adapters(config, tmp_path / "public", judge=FunctionJudge(lambda a, b, p: Judgement(1, "")), private_cache_dir=tmp_path / "private")
        for n in range(30):
            assert len(describer.describe([b"frame"], f"prompt {n}", private=False)) == 60_000
    finally:
        httpd.shutdown()
        httpd.server_close()
    assert describer.cache.bytes <= 2**20 and _disk_bytes(tmp_path / "public") <= 2**20
    assert describer.cache.entries == 2**20 // 60_000


# --- what stays beside the outputs -------------------------------------------------------------------------


def _clips() -> list[ActionClip]:
    actions = [("c1", "wave", "P1"), ("c2", "walk", "P1"), ("c3", "wave", "P2"), ("c4", "walk", "P2")]
    return [ActionClip(c, f"s{c}", a, p, [f"{c}-original".encode()], [f"{c}-mesh".encode()]) for c, a, p in actions]


def _describe(frames, prompt):
    clip, kind = frames[0].decode().split("-")
    words = "raises right arm waves hand" if clip in ("c1", "c3") else "walks forward legs swing"
    if kind == "original":
        return f"SOURCE-DERIVED: a child in a red shirt {words} in a kitchen."
    return f"The figure {words}."


def _judge(first, second, prompt):
    score = OverlapJudge().judge(first, second, prompt).similarity_pct
    return Judgement(score, f"both mention: {first[:40]}")  # a rationale may repeat a description


def test_only_mesh_descriptions_are_cached_beside_the_outputs(tmp_path):
    out_cache, private_cache = tmp_path / "out" / "work" / "audit-cache", tmp_path / "private" / "audit-cache"
    config = PipelineConfig()
    action = config.audit.action.model_copy(update={"repeats": 2, "bootstrap_samples": 200})
    calls = []

    def describe(frames, prompt):
        calls.append(frames)
        return _describe(frames, prompt)

    for expected_calls in (12, 12):  # 4 clips x (2 originals + 1 mesh); the rerun is served by both caches
        describer, judge = reliable_adapters(config, out_cache, FunctionDescriber(describe), FunctionJudge(_judge), private_cache_dir=private_cache)
        result = measure_action_preservation(_clips(), describer, judge, action)
        assert result.complete and len(calls) == expected_calls
    public = [json.loads(p.read_text()) for p in _files(out_cache)]
    assert sorted(e["text"] for e in public) == sorted(_describe([f"{c}-mesh".encode()], "") for c in ("c1", "c2", "c3", "c4"))
    assert not any(b"SOURCE-DERIVED" in p.read_bytes() for p in (tmp_path / "out").rglob("*") if p.is_file())
    private = [json.loads(p.read_text()) for p in _files(private_cache)]
    assert sum("SOURCE-DERIVED" in e.get("text", "") for e in private) == 8  # 4 clips x 2 repeats
    assert any("SOURCE-DERIVED" in e.get("rationale", "") for e in private)  # judgements are private too


def test_a_call_not_marked_public_is_kept_private(tmp_path):
    public, private = ResponseCache(tmp_path / "public"), ResponseCache(tmp_path / "private")
    describer = ReliableDescriber(FunctionDescriber(_describe), CallPolicy(), public, private_cache=private)
    judge = ReliableJudge(FunctionJudge(_judge), CallPolicy(), public, private_cache=private)
    describer.describe([b"c1-original"], "p")
    judge.judge("a", "b", "p")
    assert (public.entries, private.entries) == (0, 2)
    describer.describe([b"c1-mesh"], "p", private=False)
    assert (public.entries, private.entries) == (1, 2)
