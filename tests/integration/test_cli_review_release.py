"""The steward's loop end to end, with the real detector: a run releases nobody (the child's
role is only proposed), the steward names who is whom from the preview with ``anonymizer
review``, and the next run releases the consented child and prints the release folder.

The scene is test_release_consent_video's: a consented 6-year-old on the left, an adult without
consent on the right, ten frames.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from typer.testing import CliRunner

from anonymizer.cli import app
from anonymizer.core.pseudonym import clip_pseudonym
from anonymizer.pipeline.runner import source_digest

from test_release_consent_video import _scene

SECRET = b"cli-review-release-secret-0123456789"

pytestmark = pytest.mark.slow


def test_review_names_the_child_and_the_next_run_releases_her(tmp_path):
    private, out = tmp_path / "private", tmp_path / "out"
    private.mkdir()
    source, _ = _scene(private)
    key = tmp_path / "steward.key"
    key.write_bytes(SECRET)
    roster = tmp_path / "roster.csv"
    roster.write_text("label,role,age_months,sex,height_cm,consent\nKID,child,72,,,yes\nMOTHER,adult,420,f,,no\n")
    pipeline = tmp_path / "pipeline.toml"
    pipeline.write_text(
        '[executor]\nkind = "inline"\n'
        '[audit.gates.switched_off]\naction_preservation = "no model describes this test clip"\n'
        'reidentification = "one clip: nobody to link across clips"\n'
        "[package]\nusd = false\nbvh = false\ngltf = false\n"
    )
    args = ["run", str(pipeline), "--input", str(source), "--out", str(out), "--private-dir", str(private),
            "--key-file", str(key), "--roster", str(roster), "--quiet"]
    runner = CliRunner()
    first = runner.invoke(app, args)
    assert first.exit_code == 0, first.output
    lines = [l.strip() for l in first.output.splitlines()]
    (said,) = [l for l in lines if l.startswith("release: ")]
    assert said.startswith("release: nobody released (none of the "), first.output
    (line,) = [l for l in lines if l.startswith(f"{source}: ")]
    assert ", 0 subjects released (" in line, line

    # The steward looks at the preview: the shorter of the two long tracks is the child.
    clip_id = clip_pseudonym(SECRET, source_digest(source))
    tracks = json.loads((private / "preview" / clip_id / "tracks.json").read_text())["tracks"]
    people = sorted((t for t in tracks if t["fitted"]), key=lambda t: t["first_frame"] - t["last_frame"])[:2]
    child, adult = sorted(people, key=lambda t: t["height_m"])
    review = runner.invoke(app, ["review", str(source), "--private-dir", str(private), "--key-file", str(key),
                                 "--name", f"{child['track_id']}=KID", "--name", f"{adult['track_id']}=MOTHER"])
    assert review.exit_code == 0, review.output

    second = runner.invoke(app, args)
    assert second.exit_code == 0, second.output
    lines = [l.strip() for l in second.output.splitlines()]
    (line,) = [l for l in lines if l.startswith(f"{source}: ")]
    assert ", 1 subject released (" in line, line
    (said,) = [l for l in lines if l.startswith("release: ")]
    release = out / "release"
    assert said.startswith(f"release: {release}"), second.output
    folder = said.split(": ", 1)[1]
    assert len(json.loads((Path(folder) / "manifest.json").read_text())["subjects"]) == 1
