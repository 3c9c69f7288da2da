"""The paths users hit that used to crash: each ends in one clear line naming the file at fault."""

from __future__ import annotations

import logging
import os
import socket
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from anonymizer.audit.config import Mitigation, ReidConfig
from anonymizer.shapes.mitigation import compute_released_shapes
from anonymizer.core.errors import ConfigError, InputError
from anonymizer.fit.cues import load_calibration
from anonymizer.ingest.config import IngestConfig
from anonymizer.ingest.source import probe_source
from anonymizer.pipeline.config import ExecutorConfig, PipelineConfig
from anonymizer.pipeline.lock import LOCK_FILE, OutputInUse, output_lock
from anonymizer.pipeline.runner import WORK_DIR, run_pipeline
from anonymizer.track.config import RolesConfig
from anonymizer.track.roles import TrackEvidence, assign_roles, load_overrides, load_roster

CAMERA_TOML = "fx = 500\nfy = 500\ncx = 320\ncy = 240\n"


@pytest.mark.parametrize("mitigation", list(Mitigation))
def test_a_run_without_tracks_releases_no_shape_and_needs_no_body(mitigation):
    # Every input failing, or nobody in any of them, used to end in "a shape mitigation needs the
    # body model for standing heights": the runner builds the body only when there are tracks.
    assert compute_released_shapes([], ReidConfig(mitigation=mitigation), None) == []


@pytest.mark.parametrize(
    ("name", "text", "key"),
    [
        ("cx.toml", CAMERA_TOML.replace("cx = 320", "cx = nan"), "cx"),
        ("translation.toml", CAMERA_TOML + "translation = [0.0, inf, 0.0]\n", "translation.1"),
        ("offset.toml", CAMERA_TOML + "floor_offset = -inf\n", "floor_offset"),
        ("overflow.toml", CAMERA_TOML + "floor_offset = 1e400\n", "floor_offset"),
        ("normal.toml", CAMERA_TOML + "floor_normal = [0.0, nan, 1.0]\n", "floor_normal.1"),
        ("cx.json", '{"fx": 500, "fy": 500, "cx": NaN, "cy": 240}', "cx"),
        ("translation.json", '{"fx": 500, "fy": 500, "cx": 320, "cy": 240, "translation": [0, 0, Infinity]}', "translation.2"),
    ],
)
def test_a_camera_file_with_nan_or_inf_names_the_file_and_the_key(tmp_path, name, text, key):
    path = tmp_path / name
    path.write_text(text)
    with pytest.raises(ConfigError) as info:
        load_calibration(path)
    message = str(info.value)
    assert message.startswith(f"{path}: ") and f"{key}: " in message and "finite" in message


def test_a_finite_camera_file_still_loads(tmp_path):
    path = tmp_path / "camera.toml"
    path.write_text(CAMERA_TOML + "translation = [0.0, 1.2, 0.0]\nfloor_offset = -0.5\n")
    assert load_calibration(path).translation == (0.0, 1.2, 0.0)


def test_a_roster_without_consent_age_or_height_columns_warns_and_consents_nobody(tmp_path, caplog):
    path = tmp_path / "roster.csv"
    path.write_text("label,role,sex\nC01,child,f\nC02,child,m\n")
    with caplog.at_level(logging.WARNING, logger="anonymizer.track.roles"):
        roster = load_roster(path)
    (record,) = [r for r in caplog.records if r.name == "anonymizer.track.roles"]
    message = record.getMessage()
    assert str(path) in message and "consent, age_months, height_cm" in message and "nobody is released" in message
    assert not any(s.consent for s in roster.subjects)


def test_a_toml_roster_without_consent_warns(tmp_path, caplog):
    path = tmp_path / "roster.toml"
    path.write_text('[[subject]]\nlabel = "C01"\nrole = "child"\nage_months = 60\nheight_cm = 110\n')
    with caplog.at_level(logging.WARNING, logger="anonymizer.track.roles"):
        roster = load_roster(path)
    messages = [r.getMessage() for r in caplog.records if r.name == "anonymizer.track.roles"]
    assert messages == [f"{path}: the roster has no consent column: no subject has consented, so nobody is released"]
    assert roster.subjects[0].consent is False


def test_a_complete_roster_reads_without_a_warning(tmp_path, caplog):
    path = tmp_path / "roster.csv"
    path.write_text("label,role,age_months,sex,height_cm,consent\nC01,child,74,f,117,yes\n")
    with caplog.at_level(logging.WARNING, logger="anonymizer.track.roles"):
        load_roster(path)
    assert not [r for r in caplog.records if r.name == "anonymizer.track.roles"]


def test_a_header_only_roster_warns_that_it_lists_nobody(tmp_path, caplog):
    path = tmp_path / "roster.csv"
    path.write_text("label,role,age_months,sex,height_cm,consent\n")
    with caplog.at_level(logging.WARNING, logger="anonymizer.track.roles"):
        assert load_roster(path).subjects == []
    (record,) = [r for r in caplog.records if r.name == "anonymizer.track.roles"]
    assert str(path) in record.getMessage() and "lists no subject" in record.getMessage()


def test_override_problems_name_the_override_file(tmp_path):
    roster_path = tmp_path / "roster.csv"
    roster_path.write_text("label,role,age_months,sex,height_cm,consent\nC01,child,74,f,117,yes\n")
    override = tmp_path / "overrides" / "clip0.toml"
    override.parent.mkdir()
    override.write_text('[[track]]\nid = 7\nrole = "adult"\n[[track]]\nid = 0\nsubject = "Z99"\n')
    evidence = [TrackEvidence(0, "s0", apparent_age_years=6.0, height_m=1.15)]
    with pytest.raises(InputError) as info:
        # The fit stage names the clip, not the path (it reads content only); the file read wins.
        assign_roles(evidence, RolesConfig(), load_roster(roster_path), load_overrides(override), overrides_file="override file of clip clip0")
    assert info.value.file == str(override)
    assert "track 7 is not a track of this clip" in info.value.problem and "'Z99' is not in the roster" in info.value.problem


def test_a_folder_of_symlink_loops_says_so(tmp_path):
    folder = tmp_path / "frames"
    folder.mkdir()
    os.symlink("b.png", folder / "a.png")
    os.symlink("a.png", folder / "b.png")
    with pytest.raises(InputError) as info:
        probe_source(folder, IngestConfig())
    assert info.value.file == str(folder)
    assert "no images" in info.value.problem and "2 symbolic link(s)" in info.value.problem and "a.png, b.png" in info.value.problem


def test_a_one_pixel_frame_renders():
    # pyrender hands back read-only views of its buffer; a frame one row high used to stay one.
    from anonymizer.core.records import Camera
    from anonymizer.render.offscreen import MeshRenderer

    with MeshRenderer(Camera(fx=1.0, fy=1.0, cx=0.5, cy=0.5, width=1, height=1)) as renderer:
        image = renderer.render([])
    assert image.shape == (1, 1, 3) and image.dtype == np.uint8


def test_a_second_holder_of_an_output_is_refused_with_who_holds_it(tmp_path):
    out = tmp_path / "out"
    with output_lock(out) as lock_file:
        assert lock_file == out / LOCK_FILE
        with pytest.raises(OutputInUse) as info:
            with output_lock(out):
                pass
        message = str(info.value)
        assert str(out) in message and f"pid {os.getpid()} on {socket.gethostname()}, started " in message
    assert (out / LOCK_FILE).read_text() == ""  # released and cleared
    with output_lock(out):
        pass


def test_a_lock_dies_with_its_process(tmp_path):
    out = tmp_path / "out"
    holder = subprocess.Popen(
        [sys.executable, "-c", textwrap.dedent(f"""
            import sys, time
            from anonymizer.pipeline.lock import output_lock
            with output_lock({str(out)!r}):
                print("held", flush=True)
                time.sleep(60)
        """)],
        stdout=subprocess.PIPE, text=True,
    )
    try:
        assert holder.stdout.readline().strip() == "held"
        with pytest.raises(OutputInUse, match=f"pid {holder.pid} on "):
            with output_lock(out):
                pass
    finally:
        holder.kill()  # SIGKILL: no finally of the holder runs
        holder.wait()
    with output_lock(out):
        pass


def test_a_run_on_a_held_output_does_no_work(tmp_path):
    out = tmp_path / "out"
    source = tmp_path / "clip.mp4"
    source.write_bytes(b"not read")
    config = PipelineConfig(executor=ExecutorConfig(kind="inline"))
    with output_lock(out):
        with pytest.raises(OutputInUse):
            run_pipeline(config, [source], out, tmp_path / "private", b"secret-0123456789abcdef")
    assert not (out / WORK_DIR).exists()
