"""What the steward's terminal says, checked without running a stage: an input that failed says at
which stage and the run says to fix it (not to look for people), the next steps name the run's own
folders as commands the CLI accepts, a fit device this machine lacks is refused before any stage,
bracketed text (TOML tables, a steward's reasons) survives Rich, the bar's clock is the stage's
wall time, and anny is built where its notice can be seen."""

from __future__ import annotations

import logging
import shlex
from pathlib import Path
from types import SimpleNamespace

import pytest
import torch
from typer.testing import CliRunner

from anonymizer import cli
from anonymizer.cli import app
from anonymizer.core.errors import AnonymizerError, ConfigError
from anonymizer.pipeline import outcome as outcomes
from anonymizer.pipeline.outcome import FAILURE_STEP, InputOutcome, RunPlaces, next_steps
from anonymizer.pipeline.runner import Failure
from anonymizer.terminal import RichProgress

DEFAULT_PIPELINE = Path(__file__).resolve().parents[2] / "pipelines" / "default.toml"
NO_CUDA = not torch.cuda.is_available()


def _result(tmp_path, clips, keys, failures=()):
    return SimpleNamespace(
        out_dir=tmp_path, clips=clips, keys=keys, failures=list(failures), released=None, report=None,
        report_path=tmp_path / "report" / "audit.json",
    )  # fmt: skip


def test_an_input_that_failed_says_at_which_stage(tmp_path, monkeypatch):
    summaries = {("track", "t-b"): {"tracks": 2}, ("track", "t-c"): {"tracks": 1}, ("fit", "f-c"): {"tracks": 1}}
    monkeypatch.setattr(outcomes, "_summary", lambda store, stage, key: summaries.get((stage, key)))
    clips = {"ca": "a.mp4", "cb": "b.mp4", "cc": "c.mp4"}
    keys = {"ca": {}, "cb": {"track": "t-b", "fit": "f-b"}, "cc": {"track": "t-c", "fit": "f-c", "render": "r-c"}}
    failures = [Failure("a.mp4", "keypoints", "boom"), Failure("b.mp4", "fit", "AssertionError: Torch not compiled with CUDA enabled"),
                Failure("c.mp4", "render", "no EGL")]
    lines = {o.source: o for o in outcomes.input_outcomes(_result(tmp_path, clips, keys, failures))}
    assert lines["a.mp4"].line() == "a.mp4: the keypoints stage failed (see the failures above)"
    # Not "2 tracks found, 0 fitted": nobody was fitted because the fit failed, not for a reason of the tracks.
    assert lines["b.mp4"].line() == "b.mp4: 2 tracks found, the fit stage failed (see the failures above)"
    assert lines["c.mp4"].line() == "c.mp4: 1 track found, 1 fitted, the render stage failed (see the failures above)"
    assert all(o.next_steps() == [FAILURE_STEP] for o in lines.values())
    assert InputOutcome("d.mp4", "cd", tracked=0).line() == "d.mp4: no person found"


def test_a_run_whose_fits_failed_says_to_fix_them_not_to_look_for_people(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(outcomes, "_summary", lambda store, stage, key: {"tracks": 2} if stage == "track" else None)
    result = _result(tmp_path, {"cw": "walk.mp4"}, {"cw": {"track": "t", "fit": "f"}}, [Failure("walk.mp4", "fit", "no CUDA")])
    cli._print_outcomes(result, {}, None)
    (release,) = [l for l in capsys.readouterr().err.splitlines() if l.startswith("release: ")]
    assert release == f"release: nobody released (no track was fitted); no release folder was written. Next: {FAILURE_STEP}."

    # Tracks found but none fitted, with no failure: the lines above say why, not "show people".
    monkeypatch.setattr(outcomes, "_summary", lambda store, stage, key: {"tracks": 2} if stage == "track" else {"tracks": 0, "tracks_left_out": {"too_short": 2}})
    cli._print_outcomes(_result(tmp_path, {"cw": "walk.mp4"}, {"cw": {"track": "t", "fit": "f"}}), {}, None)
    err = capsys.readouterr().err.splitlines()
    assert "  walk.mp4: 2 tracks found, 0 fitted (left out: 2 too short)" in err
    (release,) = [l for l in err if l.startswith("release: ")]
    assert "why each input's tracks were left out" in release and "show people" not in release

    monkeypatch.setattr(outcomes, "_summary", lambda store, stage, key: {"tracks": 0})
    cli._print_outcomes(_result(tmp_path, {"cw": "blank.mp4"}, {"cw": {"track": "t", "fit": "f"}}), {}, None)
    (release,) = [l for l in capsys.readouterr().err.splitlines() if l.startswith("release: ")]
    assert release.startswith("release: nobody released (no person was found in any input)") and release.endswith("check the inputs show people.")


def test_the_next_steps_are_commands_the_cli_accepts_naming_the_runs_own_folders(tmp_path, monkeypatch):
    from anonymizer.audit.report import ACTION_GATE, NOT_MEASURED_BY_RUN

    private, out, key = tmp_path / "my private", tmp_path / "out", tmp_path / "steward.key"
    key.write_bytes(b"next-steps-test-secret-0123456789")
    places = RunPlaces(private_dir=str(private), out=str(out), pipeline=str(DEFAULT_PIPELINE), key_file=str(key))
    review, measure = next_steps([["role child, unconfirmed"], [f"{ACTION_GATE} ({NOT_MEASURED_BY_RUN})"]], "my clip.mp4", places)
    assert f"--private-dir {shlex.quote(str(private))} --key-file {key}" in review and "review 'my clip.mp4'" in review
    assert f"--out {out} --private-dir {shlex.quote(str(private))} --key-file {key}" in measure

    def command(step: str) -> list[str]:
        return shlex.split(step.split("`")[1])[1:]  # the text between backquotes, less "anonymizer"

    # The review command parses (it stops at the missing preview, past every option).
    (tmp_path / "my clip.mp4").write_bytes(b"not a video, but a file to hash")
    monkeypatch.chdir(tmp_path)
    reviewed = CliRunner().invoke(app, [a.replace("TRACK=LABEL", "0=C01") for a in command(review)])
    assert reviewed.exit_code == 2 and "no preview of this clip" in reviewed.output, reviewed.output

    # So does the audit command, up to the audit itself; it used to lack the --private-dir it requires.
    import anonymizer.pipeline.audit as full_audit

    def stop(*args, **kwargs):
        raise AnonymizerError("stopped by the test")

    monkeypatch.setattr(full_audit, "run_audit", stop)
    labels = tmp_path / "labels.csv"
    labels.write_text("source,action,person\nmy clip.mp4,wave,P1\n")
    audited = CliRunner().invoke(app, [str(labels) if a == "<labels.csv>" else a for a in command(measure)])
    assert audited.exit_code == 2 and "stopped by the test" in audited.output, audited.output
    # A run told --no-preview has no preview to look at: the step says to write it first.
    (unseen,) = next_steps([["role child, unconfirmed"]], "a.mp4", RunPlaces(previews=False))
    assert unseen.startswith("run again without --no-preview to write the previews, then look at the preview")
    # Where the CLI knows nothing, placeholders stand in.
    (plain,) = next_steps([["role child, unconfirmed"]])
    assert "`anonymizer review <input> --private-dir ... --name TRACK=LABEL`" in plain


def test_a_fit_device_this_machine_lacks_is_refused_before_any_stage(tmp_path):
    cli._check_device("cpu", "--device")
    with pytest.raises(ConfigError, match="not a torch device"):
        cli._check_device("gpu0", "--device")
    if not NO_CUDA:
        pytest.skip("this machine has a CUDA GPU: nothing to refuse")
    with pytest.raises(ConfigError, match="sees no CUDA GPU"):
        cli._check_device("cuda:1", "--device")
    key = tmp_path / "steward.key"
    key.write_bytes(b"device-test-secret-0123456789abcdef")
    video = tmp_path / "clip.mp4"
    video.write_bytes(b"never read")
    out = tmp_path / "out"
    ran = CliRunner().invoke(app, ["run", str(DEFAULT_PIPELINE), "--input", str(video), "--out", str(out), "--private-dir",
                                   str(tmp_path / "private"), "--key-file", str(key), "--device", "cuda", "--quiet"])
    assert ran.exit_code == 2, ran.output
    assert ran.output.startswith("error: --device: fit device 'cuda': this machine's torch sees no CUDA GPU"), ran.output
    assert not out.exists()  # no stage ran


def test_bracketed_text_in_the_audit_summary_and_verify_survives_rich(tmp_path, monkeypatch):
    import anonymizer.package.release as release
    import anonymizer.pipeline.audit as full_audit

    reason = "action preservation: not measured (or [audit.gates.switched_off] action_preservation with a reason)"
    report = SimpleNamespace(
        action_preservation=None, reidentification=None, subjects=[], missing=["re-identification: see [audit.reid]"], flags=[],
        switched_off=[SimpleNamespace(gate="reidentification", reason="one clip [nobody to link]")],
        release=[SimpleNamespace(subject_id="s1", clip_id="c1", released=False, decided_by=[reason])], stand_ins=[], decision="incomplete", passed=False,
    )  # fmt: skip
    run = SimpleNamespace(stages={}, report=None, notices=[], failures=[])
    done = SimpleNamespace(report=report, run=run, html_path=tmp_path / "audit.html", json_path=tmp_path / "audit-full.json")
    monkeypatch.setattr(full_audit, "run_audit", lambda *a, **k: done)
    labels = tmp_path / "labels.csv"
    labels.write_text("source,action,person\nclip.mp4,wave,P1\n")
    key = tmp_path / "steward.key"
    key.write_bytes(b"bracket-test-secret-0123456789abcd")
    audited = CliRunner().invoke(app, ["audit", str(DEFAULT_PIPELINE), "--labels", str(labels), "--out", str(tmp_path / "out"),
                                       "--private-dir", str(tmp_path / "private"), "--key-file", str(key), "--quiet"])
    assert audited.exit_code == 1, audited.output
    text = " ".join(audited.output.split())
    assert f"release s1 in clip c1: not released: {reason}" in text
    assert "see [audit.reid]" in text and "one clip [nobody to link]" in text

    monkeypatch.setattr(release, "verify_release", lambda folder, schema_dir=None, public_key=None: ["croissant.json: [recordSet] has no field"])
    try:
        verified = CliRunner().invoke(app, ["verify", str(tmp_path)])
    finally:
        logging.getLogger().handlers.clear()
    assert verified.exit_code == 1 and "croissant.json: [recordSet] has no field" in verified.output, verified.output


def test_the_bar_clock_runs_until_the_stage_ends_not_until_its_count_is_full():
    now = [100.0]
    progress = RichProgress(enabled=False, clock=lambda: now[0])
    progress.start("fit", 10)
    now[0] += 77
    progress.advance("fit", 10)  # the last person-frame counted at 1:17 ...
    now[0] += 502
    assert progress.elapsed("fit") == "9:39"  # ... and the unit still writing its output at 9:39
    progress.finish("fit")
    now[0] += 60
    assert progress.elapsed("fit") == "9:39"  # stopped when the stage ended


def test_anny_is_built_in_the_driver_only_when_this_machine_never_built_it(tmp_path, monkeypatch):
    import anny.paths

    import anonymizer.body.registry as registry
    from anonymizer.pipeline.config import PipelineConfig

    built = []
    monkeypatch.setattr(registry, "load_body_model", lambda name, **kw: built.append((name, kw)))
    cache = tmp_path / "anny-cache"
    monkeypatch.setattr(anny.paths, "get_anny_cache_path", lambda: cache)
    cli._build_anny_once(PipelineConfig())
    assert built == [("anny", {"device": "cpu"})]  # no cache: built here, where its notice is seen
    cache.mkdir()
    (cache / "model.pt").write_bytes(b"built")
    cli._build_anny_once(PipelineConfig())
    assert len(built) == 1  # built once per machine: workers load it from the cache


def test_review_writes_into_the_override_folder_the_run_read(tmp_path):
    """A run given --overrides-dir: the review writes the clip's file there (the run reads that
    folder, not <private-dir>/overrides), and the next step needs no new option."""
    import tomllib

    from anonymizer.review.preview import PreviewTrack, PreviewTracks, TRACKS_FILE, preview_dir

    private, steward_overrides = tmp_path / "private", tmp_path / "steward" / "overrides"
    clip = "c0ffee0123456789"
    tracks = [PreviewTrack(track_id=i, fitted=True, role="child", basis="proposed", confirmed=False, consented=False, height_m=1.1) for i in (0, 1)]
    preview = PreviewTracks(clip_id=clip, source="/private/clip.mp4", fit_key="k", overrides_dir=str(steward_overrides.resolve()), frames=10, tracks=tracks)
    folder = preview_dir(private, clip)
    folder.mkdir(parents=True)
    (folder / TRACKS_FILE).write_text(preview.model_dump_json())
    reviewed = CliRunner().invoke(app, ["review", clip, "--private-dir", str(private), "--role", "1=adult", "--drop", "0"])
    assert reviewed.exit_code == 0, reviewed.output
    written = steward_overrides / f"{clip}.toml"
    entries = {t["id"]: t for t in tomllib.loads(written.read_text())["track"]}
    assert entries == {0: {"id": 0, "drop": True}, 1: {"id": 1, "role": "adult"}}
    assert not (private / "overrides").exists()
    (next_line,) = [l for l in reviewed.output.splitlines() if l.startswith("next: ")]
    assert "--overrides-dir" not in next_line and "this clip is refitted" in next_line


def test_plain_progress_says_it_is_working_after_the_last_stage():
    """Off a terminal, a full audit's measurements after the last stage (or the previews) are no
    silence: a line every interval once no stage has run for a second."""
    import time

    from anonymizer.terminal import PlainProgress

    lines: list[str] = []
    with PlainProgress(interval_s=0.1, write=lines.append) as progress:
        progress.start("package", 2)
        progress.advance("package", 2)
        progress.finish("package")
        deadline = time.monotonic() + 60
        while not any(l.startswith("working: ") for l in lines) and time.monotonic() < deadline:
            time.sleep(0.05)
        progress.start("preview", 8)
        progress.advance("preview", 8)
        progress.finish("preview")
    working = [l for l in lines if l.startswith("working: ")]
    assert working and all(l.endswith(" since the package stage ended") for l in working), lines
    assert lines[-1].startswith("preview: done, 8/8 frames in ")


def test_a_stage_that_failed_ends_short_of_its_total_on_the_bar_and_in_the_lines():
    from anonymizer.terminal import PlainProgress

    bars = RichProgress(enabled=False)
    bars.start("audit", 24)
    bars.advance("audit", 8)
    bars.finish("audit")
    assert bars.counted("audit") == (8, 24)  # not filled up to 24/24 by the end of the stage
    bars.start("shapes", 0)
    bars.finish("shapes")
    assert bars.counted("shapes") == (0, 0)  # nothing to do reads 0/0, not 1/1
    lines: list[str] = []
    with PlainProgress(interval_s=60, write=lines.append) as plain:
        plain.start("audit", 24)
        plain.advance("audit", 8)
        plain.finish("audit")
        plain.start("shapes", 0)
        plain.finish("shapes")
    assert lines[1].startswith("audit: ended, 8/24 frames in ") and lines[2:] == ["shapes: nothing to run (reused, or no input left)"], lines


def test_audit_reads_the_camera_roster_and_overrides_the_run_used(tmp_path, monkeypatch):
    import anonymizer.fit.stage as fit_stage
    import anonymizer.pipeline.audit as full_audit
    from anonymizer.pipeline.record import write_run_record

    out, private = tmp_path / "out", tmp_path / "private"
    camera, roster, overrides = tmp_path / "cam7.toml", tmp_path / "roster.csv", tmp_path / "overrides"
    write_run_record(private, out, camera=camera, roster=roster, overrides_dir=overrides)
    seen = []
    monkeypatch.setattr(fit_stage, "make_fit_cues", lambda *files: seen.append(files) or None)

    def stop(*args, **kwargs):
        raise AnonymizerError("stopped by the test")

    monkeypatch.setattr(full_audit, "run_audit", stop)
    labels = tmp_path / "labels.csv"
    labels.write_text("source,action,person\nclip.mp4,wave,P1\n")
    key = tmp_path / "steward.key"
    key.write_bytes(b"record-test-secret-0123456789abcdef")
    base = ["audit", str(DEFAULT_PIPELINE), "--labels", str(labels), "--out", str(out), "--private-dir", str(private), "--key-file", str(key)]
    assert CliRunner().invoke(app, base).exit_code == 2
    assert seen == [(camera.resolve(), roster.resolve(), overrides.resolve())]
    # What the steward gives again wins over the record.
    other = tmp_path / "cam8.toml"
    assert CliRunner().invoke(app, [*base, "--camera", str(other)]).exit_code == 2
    assert seen[-1] == (other, roster.resolve(), overrides.resolve())


def test_the_contact_sheet_labels_stay_readable_on_a_720p_clip():
    """Each thumbnail is labelled after it is shrunk: the label of a 1280x720 frame is about 11
    pixels high on the 320-pixel thumbnail, not a quarter of the frame's 24."""
    import numpy as np
    from PIL import Image

    from anonymizer.review.preview import THUMB_WIDTH, _font, _thumbnail

    camera = SimpleNamespace(fx=1000.0, fy=1000.0, cx=640.0, cy=360.0)
    record = SimpleNamespace(track_id=0, joints3d=[(0.0, -0.5, 4.0), (0.0, 0.5, 4.0)])  # head at y = 235 px
    frame = Image.new("RGB", (1280, 720), (128, 128, 128))
    thumb = _thumbnail(frame, [record], {0: "track 0: child (proposed) 1.12 m"}, {0: (255, 200, 0)}, camera, _font(11))
    assert thumb.size == (THUMB_WIDTH, 180)
    pixels = np.asarray(thumb).astype(int)
    box_rows = np.flatnonzero((pixels == 0).all(axis=-1).any(axis=1))  # the label's black box
    text_rows = np.flatnonzero((np.abs(pixels - (255, 200, 0)).sum(axis=-1) < 60).any(axis=1))
    assert box_rows.size and box_rows.max() - box_rows.min() + 1 >= 10, box_rows
    assert text_rows.size >= 6  # the label's letters, in its track's colour
    assert box_rows.max() < 235 * THUMB_WIDTH / 1280 + 2  # above the head, placed in the thumbnail's pixels


def _audit_outcome(tmp_path, report):
    run = SimpleNamespace(stages={}, report=None, notices=[], failures=[])
    return SimpleNamespace(report=report, run=run, html_path=tmp_path / "audit.html", json_path=tmp_path / "audit-full.json")


def _audit_args(tmp_path, out, private):
    labels = tmp_path / "labels.csv"
    labels.write_text("source,action,person\nclip.mp4,wave,P1\n")
    key = tmp_path / "steward.key"
    key.write_bytes(b"audit-cli-test-secret-0123456789ab")
    return ["audit", str(DEFAULT_PIPELINE), "--labels", str(labels), "--out", str(out), "--private-dir", str(private), "--key-file", str(key), "--quiet"]


def test_the_audit_summary_names_the_clip_of_each_subject_line(tmp_path, monkeypatch):
    """A child in two clips has a row of gates and a release entry per clip: each line names its
    clip, so the two are told apart (they printed twice, identically)."""
    import anonymizer.pipeline.audit as full_audit

    gate = SimpleNamespace(name="agreement", passed=False)
    report = SimpleNamespace(
        action_preservation=None, reidentification=None, missing=[], flags=[], switched_off=[], stand_ins=[], decision="FAIL", passed=False,
        subjects=[SimpleNamespace(subject_id="s1", clip_id="ca", action="wave", gates=[], passed=True),
                  SimpleNamespace(subject_id="s1", clip_id="cb", action="walk", gates=[gate], passed=False)],
        release=[SimpleNamespace(subject_id="s1", clip_id="ca", released=False, decided_by=["kept out in clip cb"]),
                 SimpleNamespace(subject_id="s1", clip_id="cb", released=False, decided_by=["agreement"])],
    )  # fmt: skip
    monkeypatch.setattr(full_audit, "run_audit", lambda *a, **k: _audit_outcome(tmp_path, report))
    audited = CliRunner().invoke(app, _audit_args(tmp_path, tmp_path / "out", tmp_path / "private"))
    assert audited.exit_code == 1, audited.output
    lines = [l.strip() for l in audited.output.splitlines()]
    assert "subject s1 in clip ca (wave): pass" in lines and "subject s1 in clip cb (walk): FAIL: agreement" in lines, lines
    assert "release s1 in clip ca: not released: kept out in clip cb" in lines and "release s1 in clip cb: not released: agreement" in lines, lines


def test_a_second_audit_of_a_folder_no_run_made_uses_the_files_the_first_was_given(tmp_path, monkeypatch):
    """An audit on a fresh output folder records its camera, roster and override folder as
    `run` does: the next audit given none of them refits with the same cues, not without the
    roster (its children became unconfirmed)."""
    import anonymizer.fit.stage as fit_stage
    import anonymizer.pipeline.audit as full_audit
    from anonymizer.pipeline.record import read_run_record

    out, private = tmp_path / "out", tmp_path / "private"
    camera, roster, overrides = tmp_path / "cam7.toml", tmp_path / "roster.csv", tmp_path / "steward" / "overrides"
    seen = []
    monkeypatch.setattr(fit_stage, "make_fit_cues", lambda *files: seen.append(files) or None)
    report = SimpleNamespace(action_preservation=None, reidentification=None, subjects=[], missing=[], flags=[], switched_off=[], release=[],
                             stand_ins=[], decision="FAIL", passed=False)  # fmt: skip
    monkeypatch.setattr(full_audit, "run_audit", lambda *a, **k: _audit_outcome(tmp_path, report))
    args = _audit_args(tmp_path, out, private)
    assert read_run_record(private, out) is None  # no `anonymizer run` made this folder
    first = CliRunner().invoke(app, [*args, "--camera", str(camera), "--roster", str(roster), "--overrides-dir", str(overrides)])
    assert first.exit_code == 1, first.output
    second = CliRunner().invoke(app, args)
    assert second.exit_code == 1, second.output
    assert seen[-1] == (camera.resolve(), roster.resolve(), overrides.resolve()), seen
    # A failed audit records them too: its pipeline's outputs were made with them.
    def stop(*a, **k):
        raise AnonymizerError("stopped by the test")

    monkeypatch.setattr(full_audit, "run_audit", stop)
    other, fresh = tmp_path / "roster2.csv", tmp_path / "out2"
    assert CliRunner().invoke(app, [*_audit_args(tmp_path, fresh, private), "--roster", str(other)]).exit_code == 2
    assert read_run_record(private, fresh).roster == other.resolve()
    # Where nothing was recorded or given, the folder `anonymizer review` writes is read, as `run` reads it.
    (private / "overrides").mkdir(parents=True)
    assert CliRunner().invoke(app, _audit_args(tmp_path, tmp_path / "out3", private)).exit_code == 2
    assert seen[-1] == (None, None, private / "overrides"), seen
