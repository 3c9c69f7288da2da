"""The steward's loop on the command line: a run on tiny synthetic clips prints plain progress
lines when not on a terminal and one line per input, writes an overlay preview into the private
folder only, and ``anonymizer review`` turns what the steward decides (merge a split track, drop
a false one, name a subject) into the override files the next run reads.

The clips are flat grey videos with hand-written keypoints (detector "import"), so the real
tracker, fit and renderer run in seconds; the audit stage fails on them (the importer cannot
re-detect), which leaves every run releasing nobody.
"""

from __future__ import annotations

import json
import logging
import os
import re
import subprocess
import sys
from pathlib import Path

import av
import numpy as np
import pytest
from PIL import Image
from typer.testing import CliRunner

from anonymizer.cli import app
from anonymizer.core.pseudonym import clip_pseudonym
from anonymizer.core.records import KEYPOINT_NAMES
from anonymizer.pipeline.runner import source_digest

from test_cli_failures import FIGURE, make_video

SECRET = b"cli-review-test-secret-0123456789"
WALK_LEVEL, PAIR_LEVEL = 90, 150  # grey of each clip's background


def _person(dx: int) -> dict:
    return {"box": [60 + dx, 10, 100 + dx, 112], "score": 0.95, "keypoints": [[x + dx, y, 1.0] for x, y in FIGURE]}


def _write_keypoints(source: Path, frames: list[list[dict]]) -> None:
    lines = [json.dumps({"format": "anonymizer.keypoints", "version": 1, "keypoints": list(KEYPOINT_NAMES)})]
    lines += [json.dumps({"frame": f, "persons": persons}) for f, persons in enumerate(frames)]
    Path(str(source) + ".keypoints.json").write_text("\n".join(lines) + "\n")


@pytest.fixture(scope="module")
def steward(tmp_path_factory):
    root = tmp_path_factory.mktemp("review")
    # One child seen left then, after a jump, right: the tracker splits her in two tracks.
    walk = make_video(root / "walk.mp4", 160, 120, frames=16, level=WALK_LEVEL)
    _write_keypoints(walk, [[_person(-50)] if f < 8 else [_person(50)] for f in range(16)])
    # Two figures at once; the steward will say the right one is false.
    pair = make_video(root / "pair.mp4", 160, 120, frames=8, level=PAIR_LEVEL)
    _write_keypoints(pair, [[_person(-45), _person(45)] for _ in range(8)])
    blank = make_video(root / "blank.mp4", 160, 120, frames=8, level=200)
    _write_keypoints(blank, [[] for _ in range(8)])
    key = root / "steward.key"
    key.write_bytes(SECRET)
    pipeline = root / "pipeline.toml"
    pipeline.write_text('[executor]\nkind = "inline"\n[keypoints]\ndetector = "import"\n[fit]\nstage1_iterations = 2\nstage2_iterations = 2\n')
    roster = root / "roster.csv"
    roster.write_text("label,role,age_months,sex,height_cm,consent\nC01,child,72,f,,yes\n")
    out, private = root / "out", root / "private"
    args = ["run", str(pipeline), "--out", str(out), "--private-dir", str(private), "--key-file", str(key), "--roster", str(roster)]
    for source in (walk, pair, blank):
        args += ["--input", str(source)]
    # A pipe, not a terminal, as under nohup or CI.
    env = {**os.environ, "ANONYMIZER_PROGRESS_INTERVAL_S": "0.5", "OMP_NUM_THREADS": "1"}
    first = subprocess.run([sys.executable, "-m", "anonymizer.cli", *args], capture_output=True, text=True, env=env, timeout=900)
    clips = {name: clip_pseudonym(SECRET, source_digest(path)) for name, path in (("walk", walk), ("pair", pair), ("blank", blank))}
    return {"root": root, "out": out, "private": private, "key": key, "args": args, "first": first, "clips": clips,
            "walk": walk, "pair": pair, "blank": blank, "roster": roster, "pipeline": pipeline}


def _lines(text: str) -> list[str]:
    return [line.strip() for line in text.splitlines()]


@pytest.mark.slow
def test_progress_lines_count_frames_and_end_at_their_totals_off_a_terminal(steward):
    first = steward["first"]
    output = first.stdout + first.stderr
    assert first.returncode == 1, output  # the audit stage cannot re-detect imported keypoints
    assert "Traceback" not in output
    lines = _lines(output)
    expected = {"ingest": "3 clips", "keypoints": "32 frames", "track": "32 frames", "fit": "32 person-frames", "render": "32 frames"}
    for stage, total in expected.items():
        count, units = total.split()
        assert f"{stage}: started, {total}" in lines, output
        (done,) = [l for l in lines if l.startswith(f"{stage}: done, ")]
        assert re.fullmatch(rf"{stage}: done, {count}/{count} {units} in \d+:\d\d", done), done
        # The summary gives the stage's real wall time: the same clock the done line read.
        (summary,) = [l for l in lines if l.startswith(f"{stage} ") and " ran " in l]
        assert summary.endswith(f"({total})"), summary
    # The previews count their frames too (walk 16 + pair 8; the blank clip has nobody to show).
    assert "preview: started, 24 frames" in lines, output
    assert any(re.fullmatch(r"preview: done, 24/24 frames in \d+:\d\d", l) for l in lines), output
    (summary,) = [l for l in lines if l.startswith("preview ") and " wrote " in l]
    assert re.fullmatch(r"preview +wrote 2, reused 0 in \d+:\d\d \(24 frames\)", summary), summary
    # Periodic lines while the fit ran, though no unit reported between them.
    fit_lines = [l for l in lines if re.fullmatch(r"fit: \d+/32 person-frames \(\d+ %\), \d+:\d\d elapsed", l)]
    assert fit_lines, output
    assert all(int(l.split()[1].split("/")[0]) <= 32 for l in fit_lines)


@pytest.mark.slow
def test_each_input_ends_with_its_line_and_no_missing_release_is_claimed(steward):
    output = steward["first"].stdout + steward["first"].stderr
    lines = _lines(output)
    # Every clip's audit stage fails here (see the module docstring): each line says so after what it got to.
    failed = "the audit stage failed (see the failures above)"
    assert f"{steward['walk']}: 2 tracks found, 2 fitted, {failed}" in lines, output
    assert f"{steward['pair']}: 2 tracks found, 2 fitted, {failed}" in lines
    assert f"{steward['blank']}: no person found, {failed}" in lines
    release = steward["out"] / "release"
    assert not any(l.startswith(f"release: {release}") for l in lines), output
    (said,) = [l for l in lines if l.startswith("release: ")]
    assert said.startswith("release: nobody released (") and "anonymizer review" in said
    assert not any(release.rglob("manifest.json")) if release.exists() else True


def _preview_files(steward) -> list[Path]:
    return sorted(p for p in (steward["private"] / "preview").rglob("*") if p.is_file())


@pytest.mark.slow
def test_the_preview_shows_source_and_meshes_in_the_private_folder_and_no_byte_of_it_reaches_out(steward):
    private, out, clips = steward["private"], steward["out"], steward["clips"]
    folders = {p.name for p in (private / "preview").iterdir()}
    assert folders == {clips["walk"], clips["pair"]}  # nobody in the blank clip: nothing to look at
    walk = private / "preview" / clips["walk"]
    with av.open(str(walk / "overlay.mp4")) as container:
        frames = [f.to_ndarray(format="rgb24") for f in container.decode(video=0)]
    assert len(frames) == 16
    first = frames[0].astype(int)
    # Source pixels: the clip's grey background, untouched where no mesh is drawn ...
    assert abs(np.median(first[60:110, 140:158]) - WALK_LEVEL) < 6
    # ... and the fitted mesh drawn over the child, far from that grey (figure at x 10-50 in frame 0).
    child = first[40:100, 15:45].reshape(-1, 3)
    assert (np.abs(child - WALK_LEVEL).max(axis=1) > 30).mean() > 0.3
    sheet = Image.open(walk / "contact-sheet.png")
    assert sheet.format == "PNG" and sheet.width >= 320
    tracks = json.loads((walk / "tracks.json").read_text())
    assert [t["track_id"] for t in tracks["tracks"]] == [0, 1] and all(t["height_m"] for t in tracks["tracks"])
    # Nothing of the preview under --out: no such file, no equal file, no 256-byte run of one
    # (runs from the middle of each file: every H.264 file opens with the same encoder header).
    previews = _preview_files(steward)
    assert previews
    out_files = [p for p in out.rglob("*") if p.is_file()]
    out_bytes = {p: p.read_bytes() for p in out_files}
    for preview in previews:
        data = preview.read_bytes()
        chunks = [data[i:i + 256] for i in range(len(data) // 4, max(3 * len(data) // 4 - 256, len(data) // 4 + 1), 256)]
        for path, content in out_bytes.items():
            assert content != data, (preview, path)
            assert not any(chunk in content for chunk in chunks if len(chunk) == 256), (preview, path)
    assert not [p for p in out_files if p.name in {"overlay.mp4", "contact-sheet.png"} or "preview" in p.name]
    assert not list(out.rglob("runs")) and list((private / "runs").glob("*.json"))


@pytest.mark.slow
def test_review_writes_the_overrides_and_the_next_run_merges_drops_and_names(steward, monkeypatch):
    runner = CliRunner()
    base = ["--private-dir", str(steward["private"]), "--key-file", str(steward["key"])]
    listing = runner.invoke(app, ["review", str(steward["walk"]), *base])
    assert listing.exit_code == 0, listing.output
    assert "track 0: child (proposed)" in listing.output and "no override file yet" in listing.output
    merged = runner.invoke(app, ["review", str(steward["walk"]), *base, "--merge", "1=0"])
    assert merged.exit_code == 0, merged.output
    named = runner.invoke(app, ["review", steward["clips"]["pair"], *base, "--drop", "1", "--name", "0=C01"])
    assert named.exit_code == 0, named.output
    unknown = runner.invoke(app, ["review", str(steward["pair"]), *base, "--name", "0=Z99"])
    assert unknown.exit_code == 2 and "subject 'Z99' is not in the roster" in unknown.output
    overrides = steward["private"] / "overrides"
    assert (overrides / f"{steward['clips']['walk']}.toml").read_text().count("same_as = 0") == 1

    # The rerun reads <private>/overrides without being told; its progress is recorded.
    import anonymizer.cli as cli

    class Recorder:
        def __init__(self):
            self.totals, self.done = {}, {}

        def __enter__(self):
            return self

        def __exit__(self, *exc):
            return False

        def start(self, stage, total):
            self.totals[stage], self.done[stage] = total, 0

        def advance(self, stage, n):
            self.done[stage] += n

        def finish(self, stage):
            pass

    recorder = Recorder()
    monkeypatch.setattr(cli, "make_progress", lambda quiet: recorder)
    rerun = runner.invoke(app, steward["args"])
    lines = _lines(rerun.output)
    failed = "the audit stage failed (see the failures above)"
    assert f"{steward['walk']}: 2 tracks found, 1 fitted (left out: 1 merged into another by the steward), {failed}" in lines, rerun.output
    assert f"{steward['pair']}: 2 tracks found, 1 fitted (left out: 1 dropped by the steward), {failed}" in lines
    assert "fit        ran 2, cached 1, failed 0" in rerun.output, rerun.output  # the blank clip's fit is reused
    # Every stage that ran counted exactly its total (the fit: every tracked person-frame, the
    # merged and dropped ones included).
    assert recorder.totals["fit"] == 32 and recorder.done["fit"] == 32  # walk 16 + pair 2 x 8
    assert all(recorder.done[s] == recorder.totals[s] for s in ("ingest", "keypoints", "track", "fit", "render"))
    assert recorder.totals["preview"] == recorder.done["preview"] == 24  # both refitted clips' previews redrawn
    walk = json.loads((steward["private"] / "preview" / steward["clips"]["walk"] / "tracks.json").read_text())
    (track,) = walk["tracks"]
    assert (track["track_id"], track["first_frame"], track["last_frame"]) == (0, 0, 15)
    pair = {t["track_id"]: t for t in json.loads((steward["private"] / "preview" / steward["clips"]["pair"] / "tracks.json").read_text())["tracks"]}
    assert (pair[0]["role"], pair[0]["basis"], pair[0]["confirmed"], pair[0]["consented"]) == ("child", "override", True, True)
    assert (pair[1]["role"], pair[1]["fitted"]) == ("other", False)

    # The audit reads the roster and override folder the run used, untold.
    import anonymizer.pipeline.audit as full_audit
    from anonymizer.core.errors import AnonymizerError

    seen = {}

    def stop(config, labels, out, private_dir, secret, *, progress, fit_cues):
        seen["cues"] = fit_cues(steward["clips"]["pair"])
        raise AnonymizerError("stopped by the test")

    monkeypatch.setattr(full_audit, "run_audit", stop)
    labels = steward["root"] / "labels.csv"
    labels.write_text(f"source,action,person\n{steward['pair']},wave,P1\n")
    audit = runner.invoke(app, ["audit", str(steward["pipeline"]), "--labels", str(labels), "--out", str(steward["out"]), *base])
    assert audit.exit_code == 2 and "stopped by the test" in audit.output, audit.output
    cues = seen["cues"]
    assert cues.roster is not None and cues.roster.get("C01") is not None
    assert cues.overrides is not None and cues.overrides.dropped() == {1}


def test_version_device_workers_and_help_that_keeps_table_names():
    runner = CliRunner()
    from anonymizer import __version__

    version = runner.invoke(app, ["--version"])
    assert version.exit_code == 0 and version.output.strip() == f"anonymizer {__version__}"
    run_help = runner.invoke(app, ["run", "--help"], terminal_width=200)
    assert "--device" in run_help.output and "--workers" in run_help.output
    audit_help = " ".join(runner.invoke(app, ["audit", "--help"], terminal_width=200).output.split())
    assert "its [audit] section" in audit_help and "override [audit.action.describer].adapter" in audit_help

    from anonymizer.cli import _with_runtime
    from anonymizer.pipeline.config import PipelineConfig

    config = _with_runtime(PipelineConfig(), "cuda:1", 3)
    assert config.fit.device == "cuda:1" and config.executor.workers == 3
    assert _with_runtime(PipelineConfig(), None, None) == PipelineConfig()


def test_verify_never_wraps_a_path(tmp_path):
    deep = tmp_path / ("a" * 70) / ("b" * 70)
    deep.mkdir(parents=True)
    result = CliRunner().invoke(app, ["verify", str(deep)], terminal_width=80)
    assert result.exit_code == 1
    assert any(line.startswith(f"{deep}: ") for line in result.output.splitlines()), result.output
    assert f"1 problem(s) in {deep}" in result.output.splitlines()


def test_third_party_noise_is_silenced_and_our_lines_are_not(capsys):
    from anonymizer.terminal import setup_logging

    try:
        setup_logging(False)
        logging.getLogger("absl").warning("WARNING: The JSON-LD `@context` is not standard.")
        logging.getLogger("datasets.config").info("JAX version 0.4.30 available.")
        logging.getLogger("anonymizer.pipeline.runner").info("released shapes (none): 1 tracks")
        assert os.environ.get("TQDM_DISABLE") == "1"
    finally:
        logging.getLogger().handlers.clear()
    err = capsys.readouterr().err
    assert "released shapes (none): 1 tracks" in err
    assert "JSON-LD" not in err and "JAX version" not in err


def test_native_stderr_goes_to_the_private_log_in_this_process_and_its_children(tmp_path):
    log = tmp_path / "private" / "native-output.log"
    script = (
        "import os, subprocess, sys\n"
        "from pathlib import Path\n"
        "from anonymizer.terminal import console, native_stderr_to\n"
        f"with native_stderr_to(Path({str(log)!r})):\n"
        "    os.write(2, b'W0000 00:00:1 inference_feedback_manager.cc:114] noise\\n')\n"
        "    subprocess.run([sys.executable, '-c', 'import os; os.write(2, b\"I0000 child noise\\\\n\")'], check=True)\n"
        "    console.print('fit: done, 8/8 frames in 0:01')\n"
        "os.write(2, b'after the block\\n')\n"
    )
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert "fit: done, 8/8 frames in 0:01" in done.stderr and "after the block" in done.stderr
    assert "W0000" not in done.stderr and "child noise" not in done.stderr
    text = log.read_text()
    assert "inference_feedback_manager" in text and "I0000 child noise" in text


def test_the_anny_notice_appears_only_when_the_model_builds(caplog, monkeypatch, tmp_path):
    import anny.paths

    from anonymizer.body import anny_model

    cache = anny.paths.get_anny_cache_path()
    if not cache.is_dir() or not any(cache.iterdir()):
        pytest.skip("anny's cache is empty here: the first build is the one that should speak")
    anny_model._build_anny.cache_clear()
    with caplog.at_level(logging.INFO, logger="anonymizer.body.anny_model"):
        anny_model._build_anny("cpu")
    assert not [r for r in caplog.records if r.levelno >= logging.INFO and "building the anny body model" in r.getMessage()]


def test_verify_keeps_absl_warnings_off_the_terminal(tmp_path, monkeypatch):
    import anonymizer.package.release as release

    def noisy_verify(folder, schema_dir=None, public_key=None):
        logging.getLogger("absl").warning("WARNING: The JSON-LD `@context` is not standard. Refer to the official @context")
        return []

    # The CLI's verify calls the package's verify_release (fec805e moved it out of the reader).
    monkeypatch.setattr(release, "verify_release", noisy_verify)
    try:
        result = CliRunner().invoke(app, ["verify", str(tmp_path)])
    finally:
        logging.getLogger().handlers.clear()
    assert result.exit_code == 0, result.output
    assert "JSON-LD" not in result.output
    assert result.output.strip() == f"{tmp_path}: every file, checksum, schema and CRC verified"
