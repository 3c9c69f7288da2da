"""Render and audit benchmark: the render stage and the audit stage alone, frames/s at 720p.

The demo clip (an anny child waving, 1280x720 by default) is synthesised and run once through the
whole pipeline (not timed here: ``benchmarks/pipeline.py`` times every stage); then the render
unit and the audit unit of its clip are run again, each alone and ``--repeats`` times, into fresh
folders, reading the sealed outputs of the stages before them. Each unit is timed end to end as
the runner runs it (pose, draw, encode; decode, re-detect, pixel-leak check, report), and the best
and median of the repeats are reported with the 1-minute load average before and after, since on
a shared machine the wall figure is partly the machine's. CPU time of the process is reported too.

Set ``OMP_NUM_THREADS=1`` (and ``--threads 1``) for stage-alone figures on a busy machine.
``--profile render|audit`` prints the top of a cProfile of one more run of that stage.

    .venv/bin/python benchmarks/render.py [--seconds 4] [--width 1280 --height 720] [--repeats 3]
        [--threads 1] [--backend auto|egl|osmesa] [--profile render|audit] [--work DIR]

``--work DIR`` keeps the pipeline's output there and reuses it on the next call (same clip
settings), so a changed render or audit is measured without rerunning the stages before it;
``render_same_bytes`` then says whether the render drew the very video the first run sealed.

The last line printed is one JSON object: ``render_fps``, ``audit_fps`` (best of the repeats),
their medians, CPU frames/s, backend, frames, resolution and load averages.
"""

from __future__ import annotations

import argparse
import cProfile
import io
import json
import os
import pstats
import statistics
import tempfile
import time
from pathlib import Path

SECRET = b"benchmark-secret-0123456789abcdef"


def _sealed_key(work: Path, stage: str) -> str:
    keys = [p.name for p in (work / stage).iterdir() if p.is_dir() and not p.name.endswith(".incomplete")]
    if len(keys) != 1:
        raise SystemExit(f"expected one sealed {stage} output under {work}, found {keys}")
    return keys[0]


def _prepare(root: Path, args) -> tuple[Path, Path]:
    """(work dir of a whole pipeline run on the demo clip, its source video); runs it unless present."""
    from anonymizer.demo.job import write_demo_roster
    from anonymizer.demo.synth import SynthSpec, synthesize_clip
    from anonymizer.pipeline.config import ExecutorConfig, PipelineConfig
    from anonymizer.pipeline.runner import run_pipeline

    source = root / "private" / "bench.mp4"
    work = root / "out" / "work"
    if (work / "audit").is_dir():
        return work, source
    spec = SynthSpec(action=args.action, seconds=args.seconds, width=args.width, height=args.height)
    source.parent.mkdir(parents=True, exist_ok=True)
    started = time.perf_counter()
    synthesize_clip(spec, source, root / "private" / "truth.json")
    print(f"synthesised {spec.seconds:g} s at {spec.width}x{spec.height} in {time.perf_counter() - started:.1f} s")
    config = PipelineConfig(executor=ExecutorConfig(kind="inline", threads_per_worker=args.threads))
    cues = write_demo_roster(root / "private", source, SECRET, spec)
    started = time.perf_counter()
    result = run_pipeline(config, [source], root / "out", root / "private", SECRET, fit_cues=cues)
    if result.failures:
        raise SystemExit(f"pipeline failed: {result.failures}")
    print(f"pipeline run once in {time.perf_counter() - started:.1f} s")
    return work, source


def _unit(stage: str, work: Path, source: Path, config):
    from anonymizer.core.stage import Unit
    from anonymizer.ingest.stage import IngestOutput
    from anonymizer.pipeline.config import StageName

    reads = {"render": ("ingest", "fit", "shapes"), "audit": ("ingest", "track", "fit", "render")}[stage]
    inputs = {s: _sealed_key(work, s) for s in reads}
    return Unit(
        stage=stage,
        key="benchmark",
        clip_id=IngestOutput(work / "ingest" / inputs["ingest"]).clip().clip_id,
        code_version="benchmark",
        config=config.stage_config(StageName(stage)),
        pipeline=config,
        store_root=work,
        inputs=inputs,
        source=source if stage == "audit" else None,
    )


def _time_stage(stage: str, unit, scratch: Path, run) -> tuple[float, float, Path]:
    """(wall s, CPU s of this process, output folder) of one run of ``stage``'s unit into a fresh folder."""
    folder = Path(tempfile.mkdtemp(prefix=f"{stage}-", dir=scratch))
    cpu = time.process_time()
    started = time.perf_counter()
    run(unit, folder, lambda n: None)
    return time.perf_counter() - started, time.process_time() - cpu, folder


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--seconds", type=float, default=4.0)
    parser.add_argument("--width", type=int, default=1280)
    parser.add_argument("--height", type=int, default=720)
    parser.add_argument("--action", default="wave")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--backend", choices=("auto", "egl", "osmesa"), default="auto")
    parser.add_argument("--stages", default="render,audit")
    parser.add_argument("--profile", choices=("render", "audit"))
    parser.add_argument("--work", type=Path, help="keep the pipeline's output here and reuse it")
    args = parser.parse_args()

    import torch

    torch.set_num_threads(args.threads)
    from anonymizer.audit import stage as audit_stage
    from anonymizer.core.hashing import sha256_file
    from anonymizer.pipeline.config import ExecutorConfig, PipelineConfig
    from anonymizer.render import stage as render_stage
    from anonymizer.render.config import RenderConfig
    from anonymizer.render.offscreen import select_backend

    backend = select_backend(args.backend)
    runs = {"render": render_stage.run, "audit": audit_stage.run}
    with tempfile.TemporaryDirectory() as tmp:
        root = args.work or Path(tmp)
        work, source = _prepare(root, args)
        config = PipelineConfig(
            executor=ExecutorConfig(kind="inline", threads_per_worker=args.threads),
            render=RenderConfig(backend=backend),
        )
        scratch = Path(tmp) / "scratch"
        scratch.mkdir()
        n_frames = round(args.seconds * 25)
        figures: dict = {"backend": backend, "frames": n_frames, "resolution": f"{args.width}x{args.height}"}
        figures["load_before"] = round(os.getloadavg()[0], 2)
        print(f"{'stage':<8} {'best fps':>9} {'median fps':>11} {'cpu fps':>8}  (load {figures['load_before']:.2f})")
        for stage in args.stages.split(","):
            unit = _unit(stage, work, source, config)
            *_, folder = _time_stage(stage, unit, scratch, runs[stage])  # warm: imports, model loads, GL context
            walls, cpus, _ = zip(*(_time_stage(stage, unit, scratch, runs[stage]) for _ in range(args.repeats)))
            if stage == "render":
                # Whether this code draws the same video as the code that made the sealed one.
                sealed = work / "render" / _sealed_key(work, "render") / "mesh.mp4"
                figures["render_same_bytes"] = sha256_file(folder / "mesh.mp4") == sha256_file(sealed)
            figures[f"{stage}_fps"] = round(n_frames / min(walls), 2)
            figures[f"{stage}_median_fps"] = round(n_frames / statistics.median(walls), 2)
            figures[f"{stage}_cpu_fps"] = round(n_frames / min(cpus), 2)
            print(f"{stage:<8} {figures[f'{stage}_fps']:9.2f} {figures[f'{stage}_median_fps']:11.2f} {figures[f'{stage}_cpu_fps']:8.2f}")
        if args.profile:
            unit = _unit(args.profile, work, source, config)
            profiler = cProfile.Profile()
            profiler.enable()
            _time_stage(args.profile, unit, scratch, runs[args.profile])
            profiler.disable()
            text = io.StringIO()
            pstats.Stats(profiler, stream=text).sort_stats("cumulative").print_stats(40)
            print(text.getvalue())
        figures["load_after"] = round(os.getloadavg()[0], 2)
        print(json.dumps(figures))


if __name__ == "__main__":
    main()
