"""Look before loading: ``anonymizer release info`` and a preview rendered from the shards alone."""

from __future__ import annotations

import json
import re
import shutil
from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from typer.testing import CliRunner

import anonymizer.release
from anonymizer.cli import app
from anonymizer.package.preview import preview_frames
from release_sessions import SESSIONS, build_signed_release


@pytest.fixture(scope="module")
def built(tmp_path_factory) -> Path:
    return build_signed_release(tmp_path_factory.mktemp("release"))


def test_info_prints_what_the_release_holds(built):
    result = CliRunner().invoke(app, ["release", "info", str(built.parents[1])])
    assert result.exit_code == 0, result.output
    text = " ".join(result.output.split())
    assert "subjects 2, sessions 2, frames 42" in text
    assert "formats parquet, bvh, gltf, mcap, npz, usd, video" in text
    assert "licence: other (terms in LICENSE.md)" in text and "signed" in text and "waived none" in text
    croissant = json.loads((built / "croissant.json").read_text())
    videos = [d for d in croissant["distribution"] if d.get("contentUrl", "").endswith("mesh.mp4")]  # the mesh videos too
    assert len(videos) == 2 and {d["encodingFormat"] for d in videos} == {"video/mp4"}
    as_json = CliRunner().invoke(app, ["release", "info", "--json", str(built)])
    assert json.loads(as_json.stdout)["frames"] == sum(n for _, _, n in SESSIONS)


def test_info_of_a_folder_without_a_release_is_one_line(tmp_path):
    result = CliRunner().invoke(app, ["release", "info", str(tmp_path)])
    assert result.exit_code == 2 and "expected one release" in result.output and "Traceback" not in result.output


def test_the_preview_png_shows_the_mesh_where_its_vertices_project(built, tmp_path):
    out = tmp_path / "look.png"
    result = CliRunner().invoke(app, ["release", "preview", str(built), "--out", str(out), "--frames", "3", "--scale", "0.5"])
    assert result.exit_code == 0, result.output
    session = anonymizer.release.open(built).sessions[0]
    image = np.asarray(Image.open(out).convert("RGB"))
    width, height = round(session.camera.width * 0.5), round(session.camera.height * 0.5)
    assert image.shape == (height, 3 * width, 3)
    background = image[0, 0]
    chosen = preview_frames(session, 3)
    assert len(chosen) == 3 and chosen[0] == 0 and chosen[-1] == session.n_frames - 1
    K = session.camera.intrinsics * np.array([[0.5], [0.5], [1.0]], np.float32)
    for tile, vertices in enumerate(session.vertices(chosen)):  # (V, 3) metres, camera frame
        uv = (vertices @ K.T)[:, :2] / vertices[:, 2:3]
        mask = np.abs(image[:, tile * width:(tile + 1) * width].astype(int) - background).sum(-1) > 0
        ys, xs = np.nonzero(mask)
        # The drawn body spans what its vertices span, to a pixel or two of rasterisation.
        assert abs(xs.min() - uv[:, 0].min()) < 3 and abs(xs.max() - uv[:, 0].max()) < 3
        assert abs(ys.min() - uv[:, 1].min()) < 3 and abs(ys.max() - uv[:, 1].max()) < 3
        inside = np.clip(np.round(uv).astype(int), 0, [width - 1, height - 1])
        # Nearly every vertex lands on a drawn pixel (fingers thinner than a pixel at half size may not).
        assert mask[inside[:, 1], inside[:, 0]].mean() > 0.8


def test_the_preview_mp4_has_every_frame_and_no_audio(built, tmp_path):
    import av

    # From the frame table and subject records alone: without the mesh videos and per-session files.
    bare = tmp_path / "bare"
    shutil.copytree(built, bare, ignore=shutil.ignore_patterns("clips", "*.mcap", "*.usdz", "*.glb", "*.bvh", "*.npz"))
    assert not list(bare.rglob("*.mp4"))
    out = tmp_path / "look.mp4"
    result = CliRunner().invoke(app, ["release", "preview", str(bare), "--out", str(out), "--session", SESSIONS[1][1], "--scale", "0.25"])
    assert result.exit_code == 0, result.output
    with av.open(str(out)) as container:
        assert not container.streams.audio
        assert sum(1 for _ in container.decode(video=0)) == SESSIONS[1][2]


def test_a_preview_names_an_unknown_session_or_suffix(built, tmp_path):
    unknown = CliRunner().invoke(app, ["release", "preview", str(built), "--out", str(tmp_path / "a.png"), "--session", "nope"])
    assert unknown.exit_code == 2 and "no session nope" in unknown.output
    wrong = CliRunner().invoke(app, ["release", "preview", str(built), "--out", str(tmp_path / "a.gif")])
    assert wrong.exit_code == 2 and ".png or .mp4" in wrong.output


def test_the_release_ships_a_foxglove_layout_naming_its_topics(built):
    from anonymizer.package.mcap_shard import TOPIC_SCHEMAS

    layout = json.loads((built / "foxglove-layout.json").read_text())
    text = json.dumps(layout["configById"])
    named = set(re.findall(r'"(/[a-z0-9_/]+)', text))
    assert named and {t.split(".")[0] for t in named} <= set(TOPIC_SCHEMAS), named
    assert "/keypoints/annotations" in named and "/scene/skeleton" in named
    panels = set(layout["configById"])
    assert set(re.findall(r'"([A-Za-z0-9]+![a-z]+)"', json.dumps(layout["layout"]))) == panels
