"""``anonymizer run`` on the inputs users hit: one clear line per problem, and the others finish.

Every input is tiny and synthetic (blank clips made with PyAV, symbolic-link loops, hand-written
keypoints), so the real detector, tracker and fit run in seconds.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import av
import numpy as np
import pytest
from typer.testing import CliRunner

from anonymizer.cli import app
from anonymizer.core.pseudonym import clip_pseudonym
from anonymizer.core.records import KEYPOINT_NAMES
from anonymizer.pipeline.lock import output_lock
from anonymizer.pipeline.runner import WORK_DIR, source_digest

REPO = Path(__file__).resolve().parents[2]
SECRET = b"cli-failures-test-secret-0123456789"
# A standing figure facing the camera, in the pixels of a 160x120 frame (the subject's left on
# the image's right), for detector = "import".
FIGURE = [
    (80, 18), (83, 15), (77, 15), (86, 16), (74, 16), (92, 32), (68, 32), (96, 50), (64, 50), (98, 66), (62, 66),
    (87, 66), (73, 66), (88, 86), (72, 86), (88, 105), (72, 105), (92, 110), (68, 110), (94, 109), (66, 109),
    (87, 108), (73, 108),
]


def make_video(path: Path, width: int, height: int, frames: int = 8, level: int = 200) -> Path:
    """A clip of ``frames`` flat grey frames (nobody in it)."""
    with av.open(str(path), "w") as container:
        stream = container.add_stream("mpeg4", rate=8)
        stream.width, stream.height, stream.pix_fmt = width, height, "yuv420p"
        for _ in range(frames):
            frame = av.VideoFrame.from_ndarray(np.full((height, width, 3), level, np.uint8), format="rgb24")
            for packet in stream.encode(frame):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)
    return path


def write_figure_keypoints(source: Path, frames: int = 8) -> None:
    lines = [json.dumps({"format": "anonymizer.keypoints", "version": 1, "keypoints": list(KEYPOINT_NAMES)})]
    person = {"box": [60, 10, 100, 112], "score": 0.95, "keypoints": [[x, y, 1.0] for x, y in FIGURE]}
    lines += [json.dumps({"frame": f, "persons": [person]}) for f in range(frames)]
    Path(str(source) + ".keypoints.json").write_text("\n".join(lines) + "\n")


@pytest.fixture()
def steward(tmp_path):
    key = tmp_path / "steward.key"
    key.write_bytes(SECRET)
    pipeline = tmp_path / "pipeline.toml"
    pipeline.write_text('[executor]\nkind = "inline"\n')
    return {"key": key, "pipeline": pipeline, "out": tmp_path / "out", "private": tmp_path / "private"}


def invoke(steward, inputs, *extra):
    args = ["run", str(steward["pipeline"]), "--out", str(steward["out"]), "--private-dir", str(steward["private"]),
            "--key-file", str(steward["key"]), "--quiet", *map(str, extra)]
    for path in inputs:
        args += ["--input", str(path)]
    return CliRunner().invoke(app, args)


def assert_no_crash(result) -> None:
    """The run ended through its own exit, not an exception the CLI let through."""
    assert result.exception is None or isinstance(result.exception, SystemExit), result.output
    assert "Traceback" not in result.output, result.output


def line_starting(output: str, text: str) -> str:
    """The one line of the output that begins (after its indent) with ``text``."""
    lines = [l.strip() for l in output.splitlines() if l.strip().startswith(text)]
    assert len(lines) == 1, (text, output)
    (line,) = lines
    return line


@pytest.mark.slow
def test_nobody_loops_empty_folders_repeats_and_a_one_pixel_video_each_get_their_line(tmp_path, steward):
    blank = make_video(tmp_path / "blank.mp4", 64, 48)
    pixel = make_video(tmp_path / "pixel.mp4", 1, 1)
    loops = tmp_path / "loops"
    loops.mkdir()
    os.symlink("b.png", loops / "a.png")
    os.symlink("a.png", loops / "b.png")
    empty_a, empty_b = tmp_path / "empty-a", tmp_path / "empty-b"
    empty_a.mkdir()
    empty_b.mkdir()
    # The loop folder and both empty folders hold no file: one content key for the three.
    result = invoke(steward, [blank, pixel, loops, empty_a, empty_b, blank])
    output = result.output
    assert_no_crash(result)
    assert result.exit_code == 1, output
    assert "3 input(s) failed" in output
    assert line_starting(output, f"no person found in {blank}") == f"no person found in {blank}"
    assert line_starting(output, f"no person found in {pixel}") == f"no person found in {pixel}"
    assert "symbolic link(s) in it loop or lead nowhere (a.png, b.png)" in line_starting(output, f"{loops} (ingest)")
    for empty in (empty_a, empty_b):
        line = line_starting(output, f"{empty} (ingest)")
        assert "folder holds no images" in line and "symbolic link" not in line
    # Each input ends with its line: the first blank clip its own, the repeat says it was the same.
    assert line_starting(output, f"{blank}: same") == f"{blank}: same content as {blank}, processed once: no person found in {blank}"
    assert line_starting(output, f"{blank}: no") == f"{blank}: no person found"
    assert "ingest     ran 2, cached 0, failed 1" in output  # the blank clip and the one-pixel one
    assert "package    ran 2, cached 0, failed 0" in output
    assert json.loads((steward["out"] / "report" / "audit.json").read_text())["failed_inputs"] == 3


@pytest.mark.slow
def test_overrides_naming_a_missing_track_or_an_unknown_label_name_their_file(tmp_path, steward):
    steward["pipeline"].write_text(
        '[executor]\nkind = "inline"\n[keypoints]\ndetector = "import"\n[fit]\nstage1_iterations = 2\nstage2_iterations = 2\n'
    )
    first, second = make_video(tmp_path / "first.mp4", 160, 120, level=90), make_video(tmp_path / "second.mp4", 160, 120, level=150)
    for source in (first, second):
        write_figure_keypoints(source)
    roster = tmp_path / "roster.csv"
    roster.write_text("label,role,age_months,sex,height_cm,consent\nC01,child,72,f,,yes\n")
    overrides = tmp_path / "overrides"
    overrides.mkdir()
    missing_track = overrides / f"{clip_pseudonym(SECRET, source_digest(first))}.toml"
    missing_track.write_text('[[track]]\nid = 7\nrole = "adult"\n')
    unknown_label = overrides / f"{clip_pseudonym(SECRET, source_digest(second))}.toml"
    unknown_label.write_text('[[track]]\nid = 0\nsubject = "Z99"\n')
    result = invoke(steward, [first, second], "--roster", roster, "--overrides-dir", overrides)
    output = result.output
    assert_no_crash(result)
    assert result.exit_code == 1, output
    assert "2 input(s) failed" in output
    assert line_starting(output, f"{first} (fit)") == (
        f"{first} (fit): {missing_track}: track 7 is not a track of this clip (tracks: [0])"
    )
    assert line_starting(output, f"{second} (fit)") == f"{second} (fit): {unknown_label}: track 0: subject 'Z99' is not in the roster"


def test_a_camera_file_with_nan_is_one_line_naming_file_and_key(tmp_path, steward):
    camera = tmp_path / "camera.toml"
    camera.write_text("fx = 500\nfy = 500\ncx = nan\ncy = 240\n")
    result = invoke(steward, [tmp_path / "any.mp4"], "--camera", camera)
    assert_no_crash(result)
    assert result.exit_code == 2
    assert result.output.strip() == f"error: {camera}: cx: Input should be a finite number"


def test_a_second_run_on_a_held_output_names_the_holder(tmp_path, steward):
    blank = make_video(tmp_path / "blank.mp4", 64, 48)
    with output_lock(steward["out"]):  # the first run, mid-way
        result = invoke(steward, [blank])
    assert_no_crash(result)
    assert result.exit_code == 2
    (line,) = result.output.strip().splitlines()
    assert line.startswith(f"error: {steward['out']} is in use by another run (pid {os.getpid()} on ")
    assert not (steward["out"] / WORK_DIR).exists()


def test_ctrl_c_says_what_was_kept_and_that_a_rerun_resumes(tmp_path, steward, monkeypatch):
    import anonymizer.pipeline.runner as runner

    def interrupted_run(config, inputs, out_dir, *args, **kwargs):
        for stage in ("ingest", "keypoints"):
            (Path(out_dir) / WORK_DIR / stage / "k1").mkdir(parents=True)
            (Path(out_dir) / WORK_DIR / stage / "k1" / "manifest.json").write_text("{}")
        (Path(out_dir) / WORK_DIR / "track" / "k2.incomplete").mkdir(parents=True)
        raise KeyboardInterrupt

    monkeypatch.setattr(runner, "run_pipeline", interrupted_run)
    result = invoke(steward, [tmp_path / "any.mp4"])
    assert_no_crash(result)
    assert result.exit_code == 130
    output = " ".join(result.output.split())
    assert f"interrupted: 2 finished stage output(s) (ingest 1, keypoints 1) kept under {steward['out'] / WORK_DIR}" in output
    assert "Run the same command again to resume" in output
