"""The full audit's own steps count on the progress sink as the stages do: the labels read, the
action-preservation model calls and the re-identification's tracks, each started with its
total and counted up to it, on two tiny clips of one child with the shipped fake describer and
a word-overlap judge (no model is downloaded). Off a terminal they are plain progress lines."""

from __future__ import annotations

import threading

import pytest

from anonymizer.audit.adapters import MotionDescriber
from anonymizer.audit.adapters.fake import OverlapJudge
from anonymizer.audit.review import read_labels
from anonymizer.demo.synth import SynthSpec, synthesize_clip
from anonymizer.pipeline.audit import ACTION_STEP, LABELS_STEP, REID_STEP, run_audit
from anonymizer.pipeline.config import ExecutorConfig, PipelineConfig
from anonymizer.terminal import PlainProgress

SECRET = b"audit-progress-secret-0123456789ab"

pytestmark = pytest.mark.slow


class Recorder:
    """A progress sink that keeps what it was told, in order (units report from pool threads)."""

    def __init__(self):
        self.events: list[tuple[str, str, int]] = []
        self._lock = threading.Lock()

    def start(self, stage: str, total: int) -> None:
        with self._lock:
            self.events.append(("start", stage, total))

    def advance(self, stage: str, n: int) -> None:
        with self._lock:
            self.events.append(("advance", stage, n))

    def finish(self, stage: str) -> None:
        with self._lock:
            self.events.append(("finish", stage, 0))

    def counted(self, stage: str) -> tuple[int, int]:
        (total,) = [t for kind, s, t in self.events if kind == "start" and s == stage]
        return sum(n for kind, s, n in self.events if kind == "advance" and s == stage), total


def test_the_audits_measurements_count_their_calls_and_tracks(tmp_path):
    private = tmp_path / "private"
    sources = private / "sources"
    sources.mkdir(parents=True)
    rows = ["source,action,person"]
    for name, action in (("wave", "wave"), ("walk", "walk")):
        spec = SynthSpec(action=action, seconds=0.4, fps=25, width=320, height=240, age_years=7.0, gender=0.3, seed=3)
        synthesize_clip(spec, sources / f"{name}.mp4", private / f"{name}.json")
        rows.append(f"sources/{name}.mp4,{action},child-alpha")
    labels = private / "labels.csv"
    labels.write_text("\n".join(rows) + "\n")
    config = PipelineConfig(executor=ExecutorConfig(kind="inline"))
    recorder = Recorder()
    outcome = run_audit(config, read_labels(labels), tmp_path / "out", private, SECRET, describer=MotionDescriber(), judge=OverlapJudge(),
                        progress=recorder)  # fmt: skip
    assert outcome.report.action_preservation is not None and outcome.report.reidentification is not None

    steps = [s for kind, s, _ in recorder.events if kind == "start"]
    assert steps[-3:] == [LABELS_STEP, ACTION_STEP, REID_STEP], steps  # after the pipeline's stages
    assert recorder.counted(LABELS_STEP) == (2, 2)
    # One child in two clips, each original described twice: 2 x (2 + 1) descriptions, 2 x (1 + 1)
    # scores (same child, ceiling), no pair of two children.
    assert config.audit.action.repeats == 2
    assert recorder.counted(ACTION_STEP) == (10, 10)
    assert recorder.counted(REID_STEP) == (2, 2)
    for step in (LABELS_STEP, ACTION_STEP, REID_STEP):  # each finished once, after its last count
        (last,) = [i for i, (kind, s, _) in enumerate(recorder.events) if kind == "finish" and s == step]
        assert all(i < last for i, (kind, s, _) in enumerate(recorder.events) if kind == "advance" and s == step)

    # Off a terminal, the same counts are the plain lines a steward reads in a log (everything reused now).
    lines: list[str] = []
    with PlainProgress(interval_s=60, write=lines.append) as plain:
        run_audit(config, read_labels(labels), tmp_path / "out", private, SECRET, describer=MotionDescriber(), judge=OverlapJudge(), progress=plain)
    assert any(l.startswith(f"{ACTION_STEP}: done, 10/10 model calls in ") for l in lines), lines
    assert any(l.startswith(f"{REID_STEP}: done, 2/2 tracks in ") for l in lines), lines
    assert any(l.startswith(f"{LABELS_STEP}: done, 2/2 labelled clips in ") for l in lines), lines
