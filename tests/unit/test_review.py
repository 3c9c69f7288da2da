"""The steward's review and the terminal: override decisions, merging and dropping tracks,
plain progress lines, the per-input line and the run record."""

from __future__ import annotations

import re
import time
import tomllib

import numpy as np
import pytest

from anonymizer.core.errors import InputError
from anonymizer.core.records import Role, RoleBasis
from anonymizer.pipeline.outcome import InputOutcome
from anonymizer.pipeline.record import read_run_record, record_path, write_run_record
from anonymizer.review.overrides import Decision, apply_decisions, parse_pairs
from anonymizer.review.preview import PreviewTrack, PreviewTracks
from anonymizer.terminal import PlainProgress, format_seconds
from anonymizer.track.config import RolesConfig
from anonymizer.track.roles import ClipOverrides, Roster, RosterSubject, TrackEvidence, TrackOverride, assign_roles, load_overrides, merge_tracks


def _preview(*roles: str) -> PreviewTracks:
    tracks = [
        PreviewTrack(track_id=i, fitted=True, role=role, basis="proposed", confirmed=False, consented=False, height_m=1.1 + 0.1 * i)
        for i, role in enumerate(roles)
    ]
    return PreviewTracks(clip_id="c0ffee0123456789", source="/private/clip.mp4", fit_key="k", frames=10, tracks=tracks)


ROSTER = Roster(subjects=[RosterSubject(label="C01", role=Role.CHILD, consent=True), RosterSubject(label="A01", role=Role.ADULT)])


def test_decisions_become_an_override_file_the_fit_reads(tmp_path):
    preview = _preview("child", "adult", "child", "child", "adult")
    decisions = [Decision(0, "subject", "C01"), Decision(1, "role", "adult"), Decision(2, "same_as", 0), Decision(3, "drop"), Decision(4, "confirm")]
    path = apply_decisions(tmp_path / "overrides", preview, decisions, ROSTER)
    assert path == tmp_path / "overrides" / "c0ffee0123456789.toml"
    overrides = load_overrides(path, "c0ffee0123456789")
    by_id = {t.id: t for t in overrides.track}
    assert by_id[0].subject == "C01" and by_id[1].role == Role.ADULT and by_id[2].same_as == 0 and by_id[3].drop
    assert by_id[4].role == Role.ADULT  # the proposed role, confirmed as it stood
    # A later decision on a track replaces its entry; the others stay.
    apply_decisions(tmp_path / "overrides", preview, [Decision(1, "subject", "A01")], ROSTER)
    again = {t.id: t for t in load_overrides(path).track}
    assert again[1].subject == "A01" and again[1].role is None and again[0].subject == "C01" and len(again) == 5


@pytest.mark.parametrize(
    "decision, problem",
    [
        (Decision(7, "drop"), "track 7 is not a track of clip c0ffee0123456789 (tracks: [0, 1])"),
        (Decision(0, "subject", "Z99"), "track 0: subject 'Z99' is not in the roster"),
        (Decision(0, "role", "robot"), "track 0: role 'robot' is not one of child, adult, other"),
        (Decision(0, "same_as", 0), "track 0: same as 0: name another track of the clip"),
    ],
)
def test_a_bad_decision_names_the_track_and_writes_nothing(tmp_path, decision, problem):
    with pytest.raises(InputError) as caught:
        apply_decisions(tmp_path, _preview("child", "adult"), [decision], ROSTER)
    assert problem in caught.value.problem
    assert not list(tmp_path.iterdir())


def test_pairs_are_parsed_and_a_bad_one_names_its_option():
    assert parse_pairs(["0=C01", " 2 = adult "], "--name") == [(0, "C01"), (2, "adult")]
    with pytest.raises(InputError, match="--merge: 'x=1' is not TRACK=VALUE"):
        parse_pairs(["x=1"], "--merge")


def test_an_override_entry_gives_exactly_one_decision(tmp_path):
    path = tmp_path / "c.toml"
    path.write_text('[[track]]\nid = 1\nrole = "adult"\ndrop = true\n[[track]]\nid = 2\nsame_as = 3\n[[track]]\nid = 3\ndrop = true\n')
    with pytest.raises(InputError) as caught:
        load_overrides(path)
    assert "track[0]: give exactly one of subject and role (or same_as, or drop = true, alone)" in caught.value.problem
    assert "track 2: same_as must name another track that is neither merged nor dropped" in caught.value.problem


def _frames(*numbers: int) -> dict[int, np.ndarray]:
    return {f: np.full((23, 3), f, dtype=float) for f in numbers}


def test_merging_joins_a_split_track_and_refuses_one_person_in_two_places():
    overrides = ClipOverrides(track=[TrackOverride(id=3, same_as=1)])
    per_track = {1: _frames(0, 1, 2), 2: _frames(0, 1), 3: _frames(5, 6)}
    merged = merge_tracks(per_track, overrides)
    assert sorted(merged) == [1, 2] and sorted(merged[1]) == [0, 1, 2, 5, 6]
    assert sorted(per_track[1]) == [0, 1, 2]  # the input is left as it was
    with pytest.raises(InputError, match="tracks 3 and 1 both appear in frame 2"):
        merge_tracks({1: _frames(0, 1, 2), 3: _frames(2, 3)}, overrides)
    with pytest.raises(InputError, match="track 3: same_as 1: track 1 is not a track of this clip"):
        merge_tracks({3: _frames(2, 3)}, overrides)


def test_a_dropped_track_is_other_and_a_merged_one_is_no_track_of_its_own():
    overrides = ClipOverrides(track=[TrackOverride(id=1, drop=True), TrackOverride(id=2, same_as=0)])
    evidence = [TrackEvidence(track_id=0, subject_id="s0", apparent_age_years=6.0), TrackEvidence(track_id=1, subject_id="s1", apparent_age_years=5.0)]
    decisions = {d.role.track_id: d.role for d in assign_roles(evidence, RolesConfig(), None, overrides)}
    assert sorted(decisions) == [0, 1]
    assert decisions[1].role == Role.OTHER and decisions[1].basis == RoleBasis.OVERRIDE and decisions[1].confirmed and not decisions[1].consented
    assert decisions[0].basis == RoleBasis.PROPOSED


def test_plain_progress_prints_periodic_lines_even_without_advances():
    lines: list[str] = []
    with PlainProgress(interval_s=0.05, write=lines.append) as progress:
        progress.start("fit", 40)
        progress.advance("fit", 10)
        # A long window of the fit: no unit reports, yet lines keep coming (waited for, since a
        # loaded machine may be slow to schedule the thread).
        deadline = time.monotonic() + 60
        while sum(l.startswith("fit: 10/40") for l in lines) < 2 and time.monotonic() < deadline:
            time.sleep(0.05)
        progress.advance("fit", 30)
        progress.finish("fit")
    assert lines[0] == "fit: started, 40 person-frames"
    periodic = [l for l in lines if l.startswith("fit: 10/40 person-frames (25 %), ")]
    assert len(periodic) >= 2, lines
    assert all(re.fullmatch(r"fit: 10/40 person-frames \(25 %\), \d+:\d\d elapsed", l) for l in periodic), periodic
    assert re.fullmatch(r"fit: done, 40/40 person-frames in \d+:\d\d", lines[-1]), lines[-1]


def test_format_seconds_is_the_real_duration():
    assert format_seconds(579.4) == "9:39" and format_seconds(3725) == "1:02:05" and format_seconds(0.2) == "0:00"


def test_each_input_gets_one_line_saying_what_happened():
    assert InputOutcome("a.mp4", "c", tracked=0).line() == "a.mp4: no person found"
    line = InputOutcome(
        "b.mp4", "c", tracked=3, fitted=1, left_out={"too_short": 1, "steward_dropped": 1}, released=0, packaged=True, refused=1,
        reasons={"no consent record": 1},
    ).line()
    assert line == "b.mp4: 3 tracks found, 1 fitted (left out: 1 dropped by the steward, 1 too short), 0 subjects released (1 refused: no consent record)"
    assert InputOutcome("c.mp4", "c", tracked=1, fitted=1, released=1, packaged=True).line() == "c.mp4: 1 track found, 1 fitted, 1 subject released"


def test_the_run_record_lives_in_the_private_folder_and_reads_back(tmp_path):
    out, private = tmp_path / "out", tmp_path / "private"
    roster = tmp_path / "roster.csv"
    path = write_run_record(private, out, camera=None, roster=roster, overrides_dir=tmp_path / "ov")
    assert path == record_path(private, out) and private in path.parents
    record = read_run_record(private, out)
    assert record.roster == roster.resolve() and record.overrides_dir == (tmp_path / "ov").resolve() and record.camera is None
    assert read_run_record(private, tmp_path / "other-out") is None
    path.write_text("{not json")
    assert read_run_record(private, out) is None


def test_the_override_toml_escapes_labels(tmp_path):
    path = apply_decisions(tmp_path, _preview("child"), [Decision(0, "subject", 'C"01')], Roster(subjects=[RosterSubject(label='C"01', role=Role.CHILD)]))
    assert tomllib.loads(path.read_text())["track"][0]["subject"] == 'C"01'


def test_the_release_line_names_a_folder_only_when_it_exists(tmp_path, monkeypatch, capsys):
    from types import SimpleNamespace

    import anonymizer.pipeline.outcome as outcome
    from anonymizer import cli

    packaged = [InputOutcome("a.mp4", "c1", tracked=1, fitted=1, packaged=True, refused=1, reasons={"no consent record": 1})]
    monkeypatch.setattr(outcome, "input_outcomes", lambda result: packaged)
    release = tmp_path / "out" / "release" / "anonymized-dataset" / "1.0.0"
    result = SimpleNamespace(released=None, report_path=tmp_path / "out" / "report" / "audit.json", clips={})
    cli._print_outcomes(result, {}, None)
    nobody = capsys.readouterr().err.splitlines()
    assert "  a.mp4: 1 track found, 1 fitted, 0 subjects released (1 refused: no consent record)" in nobody
    (line,) = [l for l in nobody if l.startswith("release: ")]
    assert line.startswith("release: nobody released (none of the 1 fitted track(s) that reached the release gate passed it); no release folder was written. Next: ")
    result.released = release  # a path the runner returned, but gone
    cli._print_outcomes(result, {}, None)
    assert not [l for l in capsys.readouterr().err.splitlines() if l.startswith(f"release: {release}")]
    release.mkdir(parents=True)
    cli._print_outcomes(result, {}, None)
    assert f"release: {release}" in capsys.readouterr().err.splitlines()


def test_the_next_step_names_the_gate_a_run_cannot_measure_not_a_review(monkeypatch, capsys, tmp_path):
    from types import SimpleNamespace

    import anonymizer.pipeline.outcome as outcome
    from anonymizer import cli
    from anonymizer.audit.report import ACTION_GATE, NOT_MEASURED_BY_RUN

    unmeasured = f"{ACTION_GATE} ({NOT_MEASURED_BY_RUN})"
    outcomes = [
        InputOutcome("a.mp4", "c1", tracked=1, fitted=1, packaged=True, refused=1, reasons={unmeasured: 1}, refusals=[[unmeasured]]),
        # A confirmed adult is kept out on purpose: nothing to do about it.
        InputOutcome(
            "b.mp4", "c2", tracked=1, fitted=1, packaged=True, refused=1,
            reasons={"release gate: no consent record": 1, "release gate: role adult, confirmed": 1, unmeasured: 1},
            refusals=[["release gate: no consent record", "release gate: role adult, confirmed", unmeasured]],
        ),  # fmt: skip
    ]
    monkeypatch.setattr(outcome, "input_outcomes", lambda result: outcomes)
    result = SimpleNamespace(released=None, report_path=tmp_path / "report" / "audit.json", clips={})
    cli._print_outcomes(result, {}, None)
    lines = capsys.readouterr().err.splitlines()
    (release,) = [l for l in lines if l.startswith("release: ")]
    next_step = release.split(" Next: ", 1)[1]
    assert "`anonymizer audit " in next_step and "[audit.gates.switched_off] (action_preservation" in next_step
    assert "anonymizer review" not in release
    assert lines[lines.index("  a.mp4: 1 track found, 1 fitted, 0 subjects released (1 refused: " + unmeasured + ")") + 1].startswith("    next: measure action preservation")
    (b_line,) = [i for i, l in enumerate(lines) if l.startswith("  b.mp4: ")]
    assert not lines[b_line + 1].startswith("    next: ")  # the adult's refusal needs no step

    # The same run with the gate switched off, kept out by a missing name: the review, alone.
    outcomes[:] = [InputOutcome("a.mp4", "c1", tracked=1, fitted=1, packaged=True, refused=1, refusals=[["release gate: role child, unconfirmed"]])]
    cli._print_outcomes(result, {}, None)
    (release,) = [l for l in capsys.readouterr().err.splitlines() if l.startswith("release: ")]
    assert "`anonymizer review <input> --private-dir" in release and "anonymizer audit" not in release
    # Kept out by a quality gate: the report, not a review.
    outcomes[:] = [InputOutcome("a.mp4", "c1", tracked=1, fitted=1, packaged=True, refused=1, refusals=[["pixel leak: unexplained share of a frame"]])]
    cli._print_outcomes(result, {}, None)
    (release,) = [l for l in capsys.readouterr().err.splitlines() if l.startswith("release: ")]
    assert "in the report" in release and "anonymizer review" not in release and "anonymizer audit" not in release



def test_an_action_gate_scored_by_a_stand_in_asks_for_a_real_describer():
    from anonymizer.audit.report import ACTION_GATE
    from anonymizer.pipeline.outcome import next_steps

    (step,) = next_steps([[f"{ACTION_GATE} (scored by fake-motion: a stand-in, no measurement)"]])
    assert "`anonymizer audit " in step and "a real [audit.action.describer]" in step and "action_preservation" in step


def test_the_demo_prints_the_html_report_it_wrote(monkeypatch, tmp_path):
    from types import SimpleNamespace

    from typer.testing import CliRunner

    import anonymizer.demo.job as job
    import anonymizer.pipeline.outcome as outcome
    from anonymizer.cli import app

    out = tmp_path / "demo-out"
    html = out / "report" / "audit.html"
    result = SimpleNamespace(
        stages={}, report=None, notices=[], failures=[], released=None, report_path=out / "report" / "audit.json", clips={}, ok=True,
    )  # fmt: skip
    accuracy = {"pa_mpjpe_mm": 30.0, "mpjpe_mm": 50.0, "height_error_cm": 1.0, "true_height_m": 1.1, "fitted_height_m": 1.11}
    monkeypatch.setattr(job, "run_demo", lambda *a, **k: job.DemoOutcome(result=result, accuracy=accuracy, truth_path=out / "truth.json", html_path=html))
    monkeypatch.setattr(outcome, "input_outcomes", lambda result: [])
    ran = CliRunner().invoke(app, ["demo", "--out", str(out), "--private-dir", str(tmp_path / "private"), "-q"])
    assert ran.exit_code == 0, ran.output
    lines = [l.strip() for l in ran.output.splitlines()]
    assert f"report:  {out / 'report' / 'audit.json'}" in [l for l in ran.output.splitlines()], ran.output
    assert f"html:    {html}" in lines, ran.output


def test_the_run_summary_names_the_audit_figure_as_agreement_not_accuracy(capsys):
    """The steward's terminal says what the audit's PCK is (the mesh video against the fit), as
    the report does: a reader took "PCK@0.1 1.00 -> pass" for accuracy."""
    from types import SimpleNamespace

    from anonymizer import cli

    track = SimpleNamespace(subject_id="s1", pck_005=1.0, pck_010=1.0, redetected_fraction=1.0, passed=True)
    privacy = SimpleNamespace(scanned_files=3, findings=[], audio_streams_in_outputs=0, passed=True)
    report = SimpleNamespace(clips=[SimpleNamespace(clip_id="c1", tracks=[track])], privacy=privacy)
    cli._print_run(SimpleNamespace(stages={}, report=report, notices=[], failures=[]))
    printed = capsys.readouterr()
    (line,) = [l for l in (printed.out + printed.err).splitlines() if "audit c1/s1" in l]
    assert "mesh-video agreement with the fit (not accuracy)" in line and "PCK@0.1 1.00" in line
