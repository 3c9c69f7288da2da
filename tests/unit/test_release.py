"""A whole release: layout, manifest, card, Croissant, verification, and the loader on top of it."""

from __future__ import annotations

import itertools
import json
import re
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml

import anonymizer.release
from anonymizer.package.assemble import packaged_sessions
from anonymizer.package.card import ReleaseStats, RunFacts, render_card
from anonymizer.package.config import PackageConfig
from anonymizer.package.mcap_shard import read_session_mcap
from anonymizer.package.errors import ReleaseError
from anonymizer.package.release import build_release, verify_release
from anonymizer.package.signing import release_signing_key
from anonymizer.package.stage import write_session
from anonymizer.demo.sessions import synthetic_batches, synthetic_session, with_ids
from anonymizer.pipeline.schemas import validate_record

REPO = Path(__file__).resolve().parents[2]
SESSIONS = (("s0000000000000aaa", "c00000000000000a1", 40), ("s0000000000000aaa", "c00000000000000a2", 25), ("s0000000000000bbb", "c00000000000000b1", 30))
CONFIG = PackageConfig(dataset_name="kids-motion", version="1.2.0", parquet_rows_per_shard=60)
KEY = release_signing_key(b"steward-secret-of-the-tests-0123456789")


def _session_infos():
    return [with_ids(synthetic_session(n, first_frame=5 * k), s, c) for k, (s, c, n) in enumerate(SESSIONS)]


def _build(root: Path, config: PackageConfig = CONFIG, build: str = "build-1") -> Path:
    from anonymizer.body.anny_model import AnnyBody
    from anonymizer.package.rig import SkeletonRig

    body = AnnyBody(dtype=torch.float64)
    sessions = []
    for k, info in enumerate(_session_infos()):
        work = root / "work" / f"package-{k}"
        rig = SkeletonRig.from_anny(body, info.phenotype, info.pose_bones)
        write_session(info, synthetic_batches(info, batch_size=16, seed=k), work, config, rig)
        sessions.extend(packaged_sessions(work, {}))
    release = build_release(config, sessions, root / "release", build=build, signing_key=KEY)
    assert release is not None
    return release


@pytest.fixture(scope="module")
def built(tmp_path_factory) -> Path:
    return _build(tmp_path_factory.mktemp("release"))


@pytest.fixture
def release(built, tmp_path) -> Path:
    """A private copy the test may damage."""
    copy = tmp_path / "kids-motion" / "1.2.0"
    shutil.copytree(built, copy)
    return copy


def _manifest(release: Path) -> dict:
    return json.loads((release / "manifest.json").read_text())


# --- layout, manifest, documents ------------------------------------------------------------


def test_layout_and_manifest(built):
    assert built.parts[-2:] == ("kids-motion", "1.2.0")
    files = {p.relative_to(built).as_posix() for p in built.rglob("*") if p.is_file()}
    manifest = _manifest(built)
    assert {e["path"] for e in manifest["files"]} == files - {"manifest.json", "manifest.sig"}
    assert {"README.md", "LICENSE.md", "croissant.json"} <= files
    assert {f"data/train-0000{k}-of-00002.parquet" for k in range(2)} <= files
    for subject, session, _ in SESSIONS:
        for suffix in (".mcap", ".usdz", ".bvh", ".glb"):
            assert f"subjects/{subject}/{session}{suffix}" in files
        assert f"subjects/{subject}/subject.json" in files
    assert manifest["subjects"] == sorted({s for s, _, _ in SESSIONS})
    assert manifest["frames"] == sum(n for _, _, n in SESSIONS)
    assert manifest["body_model"] == "anny" and manifest["license"] == "other"
    assert validate_record("release-manifest", manifest, REPO / "schemas") == []
    assert not any(re.search(r"20\d\d-\d\d-\d\d", (built / f).read_text(errors="ignore")) for f in files if not f.endswith((".parquet", ".mcap", ".usdz", ".glb")))


def test_release_verifies(built):
    assert verify_release(built) == []
    assert verify_release(built.parents[1]) == []  # the run's release root holds <name>/<version>/


def test_dataset_card_front_matter_and_licence(built):
    text = (built / "README.md").read_text()
    front = yaml.safe_load(text.split("---\n")[1])
    assert front["license"] == "other" and front["license_link"] == "LICENSE.md"
    assert front["configs"][0]["data_files"][0] == {"split": "train", "path": "data/train-*.parquet"}
    assert front["size_categories"] == ["n<1K"] and "anny" in front["tags"]
    assert "CC0-1.0" in text and "Apache-2.0" in text and "SMPL" not in text
    assert "**2 subjects** in **3 sessions**, **95 frames**" in text
    assert "$" not in text.split("```python")[0].replace("$schema", "")  # every template field filled


def test_card_licence_follows_the_body_model():
    stats = ReleaseStats(
        body_model="smpl-a", n_subjects=1, n_sessions=1, n_frames=10, seconds=1.0, fps=(10.0,), ages=(),
        pose_bones=("a",), keypoint_names=("k",), phenotype_labels=("beta0",), formats=(), waived={}, override_reason=None,
    )
    text = " ".join(render_card(PackageConfig(), stats).split())
    assert "SMPL Model License" in text and "SMIL Model License" in text and "CC0" not in text
    with pytest.raises(ReleaseError, match="no licence text"):
        render_card(PackageConfig(), ReleaseStats(**{**stats.__dict__, "body_model": "mystery"}))


def test_croissant_validates_with_mlcroissant_and_reads_records(built):
    import mlcroissant

    document = json.loads((built / "croissant.json").read_text())
    for key in ("rai:dataCollection", "rai:personalSensitiveInformation", "rai:dataLimitations", "rai:dataBiases"):
        assert len(document[key]) > 40, key
    dataset = mlcroissant.Dataset(jsonld=str(built / "croissant.json"))
    metadata = dataset.metadata
    assert metadata.data_collection and metadata.data_biases and metadata.data_limitations
    assert metadata.personal_sensitive_information
    files = {d["contentUrl"]: d for d in document["distribution"] if d["@type"] == "cr:FileObject"}
    # Every data file of the release (all but the documents at its root), each with its digest from the manifest.
    listed = {e["path"]: e["sha256"] for e in _manifest(built)["files"] if "/" in e["path"]}
    assert any(p.endswith("subject.json") for p in listed) and any(p.startswith("schemas/") for p in listed)
    assert {path: d["sha256"] for path, d in files.items()} == listed
    assert {d["encodingFormat"] for d in files.values()} >= {"application/x-parquet", "application/x-mcap", "model/vnd.usdz+zip",
                                                            "model/gltf-binary", "application/x-bvh", "application/x-npz", "application/json"}
    assert {f"data/train-0000{k}-of-00002.parquet" for k in range(2)} <= set(files)
    assert "url" not in document and "huggingface.co" not in json.dumps(document)  # no invented address
    assert "datePublished" not in document  # none configured: none invented
    records = list(itertools.islice(dataset.records("frames"), 3))
    assert len(records) == 3 and len(records[0]["frames/body_pose"]) == 16


def test_datasets_loads_the_release(built, tmp_path):
    import datasets

    loaded = datasets.load_dataset("parquet", data_dir=str(built / "data"), cache_dir=str(tmp_path / "hf"))["train"]
    assert loaded.num_rows == 95
    assert sorted(set(loaded["session_id"])) == sorted(c for _, c, _ in SESSIONS)


# --- verification -----------------------------------------------------------------------------

KINDS = (".mcap", ".usdz", ".bvh", ".glb", ".parquet", "subject.json", "croissant.json", "README.md", "LICENSE.md", ".schema.json")


@pytest.mark.parametrize("kind", KINDS)
def test_a_flipped_byte_in_any_kind_of_file_fails_verification(release, kind):
    target = next(p for p in sorted(release.rglob("*")) if p.is_file() and p.name.endswith(kind))
    data = bytearray(target.read_bytes())
    data[len(data) // 2] ^= 0x20
    target.write_bytes(bytes(data))
    rel = target.relative_to(release).as_posix()
    problems = verify_release(release)
    assert f"{rel}: sha256 mismatch" in problems


@pytest.mark.parametrize(("kind", "where"), [(".mcap", 0.5), (".parquet", 0.3), (".glb", 8 / 1e9), (".bvh", 0.0), ("subject.json", 0.0), ("croissant.json", 0.0)])
def test_content_checks_catch_damage_even_with_a_matching_manifest(release, kind, where):
    """Damage written before the manifest was hashed (a bad disk, a buggy writer): the
    checksums agree, the formats' own checks must not."""
    from anonymizer.core.artifacts import list_files

    target = next(p for p in sorted(release.rglob("*")) if p.is_file() and p.name.endswith(kind))
    data = bytearray(target.read_bytes())
    data[int(len(data) * where)] ^= 0x01 if kind != ".bvh" else 0x0F
    target.write_bytes(bytes(data))
    manifest = _manifest(release)
    manifest["files"] = [e.model_dump() for e in list_files(release)]
    (release / "manifest.json").write_text(json.dumps(manifest))
    rel = target.relative_to(release).as_posix()
    problems = verify_release(release)
    assert any(p.startswith(rel) for p in problems), problems


def test_missing_unlisted_and_manifest_problems(release):
    shard = next(release.rglob("*.bvh"))
    shard.unlink()
    (release / "extra.txt").write_text("not listed")
    problems = verify_release(release)
    assert f"{shard.relative_to(release).as_posix()}: missing" in problems
    assert "extra.txt: not listed in the manifest" in problems
    (release / "manifest.json").write_text("{}")
    assert any(p.startswith("manifest.json: invalid") for p in verify_release(release))
    assert verify_release(release / "nowhere") == [f"{release / 'nowhere'}: not a folder"]


def test_a_subject_document_against_its_schema(release):
    path = next(release.rglob("subject.json"))
    document = json.loads(path.read_text())
    document["sessions"][0]["fps"] = -1
    path.write_text(json.dumps(document))
    assert any("subject.json" in p and "fps" in p for p in verify_release(release))


# --- builds ---------------------------------------------------------------------------------


def test_a_rebuild_of_the_same_inputs_touches_nothing(tmp_path):
    release = _build(tmp_path)
    before = {p: p.stat().st_mtime_ns for p in release.rglob("*")}
    sessions = [s for k in range(3) for s in packaged_sessions(tmp_path / "work" / f"package-{k}", {})]
    assert build_release(CONFIG, sessions, tmp_path / "release", build="build-1", signing_key=KEY) == release
    assert {p: p.stat().st_mtime_ns for p in release.rglob("*")} == before
    build_release(CONFIG, sessions[:1], tmp_path / "release", build="build-2", signing_key=KEY)
    assert _manifest(release)["sessions"] == [SESSIONS[0][1]] and verify_release(release) == []
    # Everyone refused (a withdrawn consent): the release goes, it does not linger.
    assert build_release(CONFIG, [], tmp_path / "release", build="build-3", signing_key=KEY) is None
    assert not release.exists()


# --- the loader -----------------------------------------------------------------------------


def test_open_gives_subjects_sessions_and_arrays(built):
    release = anonymizer.release.open(built)
    assert anonymizer.release.open(built.parents[1]).path == built
    assert sorted(release.subjects) == sorted({s for s, _, _ in SESSIONS})
    infos = {i.session_id: i for i in _session_infos()}
    for k, (subject_id, session_id, n) in enumerate(SESSIONS):
        session = release.subjects[subject_id].sessions[session_id]
        arrays = session.arrays()
        expected = next(synthetic_batches(infos[session_id], batch_size=1000, seed=k))
        assert arrays["body_pose"].shape == (n, 16, 3) and arrays["joints3d"].shape == (n, 23, 3)
        np.testing.assert_array_equal(arrays["frame"], expected.frame)
        np.testing.assert_array_equal(arrays["body_pose"], expected.body_pose.astype(np.float32))
        np.testing.assert_array_equal(arrays["has_keypoints"], expected.has_keypoints)
        mcap = read_session_mcap(session.file("mcap"))
        np.testing.assert_array_equal(mcap.body_pose, arrays["body_pose"])
        np.testing.assert_array_equal(mcap.keypoints2d, arrays["keypoints2d"])
    frames = list(release.subjects[SESSIONS[1][0]].sessions[SESSIONS[1][1]].frames())
    assert len(frames) == 25 and frames[0].frame == 5 and frames[0].body_pose.shape == (16, 3)
    assert verify_release(release.path) == []


def test_open_refuses_what_is_not_one_release(built, tmp_path):
    with pytest.raises(ReleaseError, match="expected one release"):
        anonymizer.release.open(tmp_path)
    shutil.copytree(built, tmp_path / "kids-motion" / "1.3.0")
    shutil.copytree(built, tmp_path / "kids-motion" / "1.2.0")
    with pytest.raises(ReleaseError, match="expected one release"):
        anonymizer.release.open(tmp_path)


def test_torch_dataset_of_frames_and_windows(built):
    from torch.utils.data import DataLoader

    release = anonymizer.release.open(built)
    frames = release.torch_dataset()
    assert len(frames) == 95
    item = frames[40]
    assert item["body_pose"].shape == (16, 3) and item["body_pose"].dtype == torch.float32
    windows = release.torch_dataset(window=20, stride=5)
    assert len(windows) == sum((n - 20) // 5 + 1 for _, _, n in SESSIONS)
    batch = next(iter(DataLoader(windows, batch_size=4)))
    assert batch["joints3d"].shape == (4, 20, 23, 3)
    arrays = release.subjects[SESSIONS[0][0]].sessions[SESSIONS[0][1]].arrays()
    torch.testing.assert_close(windows[1]["transl"], torch.from_numpy(arrays["transl"][5:25]))
    assert all(w["session_id"] == windows[i]["session_id"] for i, w in enumerate(windows))
    assert len(release.torch_dataset(window=41)) == 0


def test_meshes_are_regenerated_with_the_body_model(built):
    from anonymizer.body.anny_model import PHENOTYPE_LABELS, AnnyBody

    session = anonymizer.release.open(built).sessions[0]
    vertices = session.vertices(slice(3, 6))
    arrays = session.arrays()
    body = AnnyBody()
    pheno = torch.tensor([[session.phenotype[k] for k in PHENOTYPE_LABELS]])
    expected = body.pose(pheno, torch.from_numpy(arrays["global_orient"][3:6]), torch.from_numpy(arrays["transl"][3:6]),
                         torch.from_numpy(arrays["body_pose"][3:6]), vertices=True).vertices.numpy()
    assert vertices.shape == (3, 13718, 3)
    np.testing.assert_allclose(vertices, expected, atol=1e-5)
    assert session.faces.shape[1] == 3 and session.faces.max() == vertices.shape[1] - 1


def test_licensed_body_models_say_what_they_need():
    from anonymizer.release.meshes import body_mesh_model

    with pytest.raises(ReleaseError, match="SMPL"):
        body_mesh_model("smpl-a")
    with pytest.raises(ReleaseError, match="unknown body model"):
        body_mesh_model("mystery")


def _run_example(code: str, release: Path) -> dict:
    code = re.sub(r'anonymizer\.release\.open\("[^"]*"\)', f"anonymizer.release.open({str(release)!r})", code)
    scope: dict = {}
    exec(compile(code, "<example>", "exec"), scope)  # noqa: S102 - the documented example, run as users would
    return scope


def _python_block(text: str) -> str:
    return re.search(r"```python\n(.*?)```", text, re.S).group(1)


def test_the_documented_loading_example_runs(built):
    block = _python_block(anonymizer.release.__doc__)
    assert len(block.strip().splitlines()) == 5
    scope = _run_example(block, built)
    assert scope["motion"]["body_pose"].shape[1:] == (16, 3)
    card_block = _python_block((built / "README.md").read_text())
    assert card_block == block
    _run_example(card_block, built)


def test_the_readme_loading_example_runs(built):
    readme = (REPO / "README.md").read_text()
    blocks = [b for b in re.findall(r"```python\n(.*?)```", readme, re.S) if "anonymizer.release.open" in b]
    assert blocks, "README.md must show how to load a release with anonymizer.release.open"
    scope = _run_example(blocks[0], built)
    assert "motion" in scope or "release" in scope


# --- the forms people already use -------------------------------------------------------------


def test_each_session_has_an_amass_like_npz_beside_its_shards(built):
    import zipfile

    release = anonymizer.release.open(built)
    for session in release.sessions:
        path = session.file("npz")
        assert path.parent == session.file("mcap").parent and path.name == f"{session.session_id}.npz"
        with np.load(path, allow_pickle=False) as npz:  # no object arrays: loads without pickles
            arrays = session.arrays()
            for key in ("global_orient", "body_pose", "transl", "joints3d", "frame", "observed"):
                np.testing.assert_array_equal(npz[key], arrays[key])
            np.testing.assert_array_equal(npz["keypoints2d"], arrays["keypoints2d"])  # NaN where undetected, equal_nan
            assert list(npz["phenotype_labels"]) == list(session.phenotype)
            np.testing.assert_allclose(npz["phenotype"], list(session.phenotype.values()), rtol=1e-6)
            assert float(npz["fps"]) == session.fps == float(npz["mocap_framerate"])
            assert list(npz["pose_bones"]) == list(session.subject.pose_bones)
            np.testing.assert_array_equal(npz["intrinsics"], session.camera.intrinsics)
            assert str(npz["gender"]) == "neutral" and str(npz["body_model"]) == "anny"
            assert "camera" in str(npz["coordinate_frame"]) and float(npz["height_m"]) == pytest.approx(session.document.height_m)
            assert float(npz["age_years"]) == session.document.age_years
            assert np.isnan(npz["age_band_years"]).all()  # these sessions were written without the run's age bands
        assert session.motion()["body_pose"].shape == (session.n_frames, 16, 3)
        # No build time in the zip: every entry carries the format's earliest date.
        with zipfile.ZipFile(path) as archive:
            assert {info.date_time for info in archive.infolist()} == {(1980, 1, 1, 0, 0, 0)}


def _backticked(text: str, start: str, end: str) -> set[str]:
    """The `names` the card's text lists between ``start`` and ``end``."""
    part = text[text.index(start):text.index(end, text.index(start))]
    return {name for quoted in re.findall(r"`([^`]+)`", part) for name in quoted.split()}


def test_the_card_lists_what_the_npz_and_the_frame_table_hold(built):
    """The card's key list of the .npz and its frame columns are the files' own: nothing listed
    that a file lacks, nothing a loader needs left out (the age band was missing once)."""
    import pyarrow.parquet as pq

    card = (built / "README.md").read_text()
    release = anonymizer.release.open(built)
    with np.load(release.sessions[0].file("npz"), allow_pickle=False) as npz:
        keys = set(npz.files)
    world_keys = {"global_orient_world", "transl_world", "joints3d_world", "world_from_camera", "gravity_world"}
    listed = _backticked(card, "gives a session as AMASS-like arrays", "Hugging Face `datasets`")
    # Aliases and bookkeeping a loader does not need: AMASS's second names, the format version,
    # the frame's wording (coordinate_frames names it), the world's fixed gravity and convention.
    unlisted = {"mocap_framerate", "surface_model_type", "npz_version", "body_model", "coordinate_frame", "world_frame", "gravity_world"}
    assert listed <= keys | world_keys, listed - keys - world_keys
    assert keys - unlisted <= listed, keys - unlisted - listed
    assert "age_band_years" in listed
    columns = set(pq.ParquetFile(str(next(built.glob("data/*.parquet")))).schema_arrow.names)
    listed = _backticked(card, "Frame columns:", "Units and frames")
    named = {c for c in columns if c.startswith("phenotype_")}
    assert listed - {"phenotype_<label>"} == columns - named and named, (listed ^ columns) - named


def test_the_npz_names_the_age_band_of_the_released_age(tmp_path):
    from dataclasses import replace

    from anonymizer.package.npz import SessionNpzWriter
    from anonymizer.package.session import age_band

    edges = (0.0, 1.0, 3.0, 6.0, 10.0, 14.0, 18.0, 65.0)
    assert age_band(6.0, edges) == (6.0, 10.0) and age_band(5.99, edges) == (3.0, 6.0)
    assert age_band(-1.0, edges) == (0.0, 1.0) and age_band(80.0, edges) == (18.0, 65.0)  # as the mitigation clamps
    info = replace(with_ids(synthetic_session(8), "s1", "c1"), age_years=8.0, age_band_years=age_band(8.0, edges))
    with SessionNpzWriter(tmp_path / "c1.npz", info) as writer:
        for batch in synthetic_batches(info, batch_size=8):
            writer.write(batch)
    with np.load(tmp_path / "c1.npz", allow_pickle=False) as npz:
        assert npz["age_band_years"].tolist() == [6.0, 10.0] and float(npz["age_years"]) == 8.0 and str(npz["gender"]) == "neutral"


def test_a_damaged_npz_is_reported_by_verify(release):
    path = next(release.glob("subjects/*/*.npz"))
    from anonymizer.package.npz import write_npz

    with np.load(path, allow_pickle=False) as npz:
        arrays = {k: npz[k] for k in npz.files}
    arrays["body_pose"] = arrays["body_pose"][:-1]
    write_npz(path, arrays)
    problems = verify_release(release)
    assert any(p.startswith(path.relative_to(release).as_posix()) and "per-frame arrays" in p for p in problems), problems


def test_frames_and_loader_items_carry_shape_and_intrinsics(built):
    release = anonymizer.release.open(built)
    session = release.sessions[0]
    frame = next(session.frames())
    np.testing.assert_allclose(frame.phenotype, list(session.phenotype.values()), rtol=1e-6)
    cam = session.camera
    assert frame.intrinsics[0, 0] == cam.fx and frame.intrinsics[1, 2] == cam.cy and frame.intrinsics[2, 2] == 1
    item = release.torch_dataset(window=10)[0]
    assert item["phenotype"].shape == (len(session.phenotype),) and item["intrinsics"].shape == (3, 3)
    torch.testing.assert_close(item["intrinsics"], torch.from_numpy(cam.intrinsics))
    assert item["image_size"].tolist() == [cam.width, cam.height]
    assert "OpenCV" in session.coordinate_frame and "not gravity-aligned" in session.coordinate_frame


def test_info_summarises_the_release_without_reading_frames(built):
    info = anonymizer.release.open(built).info()
    assert (info["subjects"], info["sessions"], info["frames"]) == (2, 3, 95)
    assert info["formats"] == ["parquet", "bvh", "gltf", "mcap", "npz", "usd"]
    assert info["license"] == CONFIG.license and info["license_file"] == "LICENSE.md"
    assert info["signed"] and info["gate"]["waived"] == {} and info["shape_mitigation"] == "not recorded"
    assert info["per_subject"]["s0000000000000aaa"] == {"sessions": 2, "frames": 65}
    json.dumps(info)  # JSON-able, for --json


def test_croissant_states_the_configured_date_and_homepage(tmp_path, caplog):
    import datetime
    import logging

    import mlcroissant

    config = CONFIG.model_copy(update={"date_published": datetime.date(2026, 11, 30), "homepage": "https://example.org/kids-motion"})
    with caplog.at_level(logging.WARNING, logger="anonymizer.package.release"):
        built = _build(tmp_path, config)
    assert "publication date" not in caplog.text
    document = json.loads((built / "croissant.json").read_text())
    assert document["datePublished"] == "2026-11-30" and document["url"] == "https://example.org/kids-motion"
    issues = mlcroissant.Dataset(jsonld=str(built / "croissant.json")).metadata.issues
    assert not issues.errors and not issues.warnings, issues.report()  # every recommended property stated
    assert anonymizer.release.open(built).info()["date_published"] == "2026-11-30"
    assert verify_release(built) == []


def test_a_release_without_a_date_says_so_where_the_steward_looks(built, tmp_path, caplog):
    import logging

    import mlcroissant

    from anonymizer.release.summary import info_lines

    info = anonymizer.release.open(built).info()
    assert info["date_published"] is None and "published (no date stated)" in " ".join(info_lines(info))
    # mlcroissant's one remark on such a release is the date.
    warnings = mlcroissant.Dataset(jsonld=str(built / "croissant.json")).metadata.issues.warnings
    assert len(warnings) == 1 and "datePublished" in next(iter(warnings))
    with caplog.at_level(logging.WARNING, logger="anonymizer.package.release"):
        _build(tmp_path)
    assert "states no publication date" in caplog.text and "date_published" in caplog.text


def test_without_a_configured_date_the_release_states_the_day_it_is_built_unless_a_source_holds_it(built, tmp_path, caplog, monkeypatch):
    """The release states the UTC day it is built on, except a day that is a source's date (its
    recording, file or metadata date: publishing that day would reveal it); a configured date wins."""
    import datetime
    import logging

    import mlcroissant

    import anonymizer.package.release as release_module
    from anonymizer.package.release import publication_date

    monkeypatch.setattr(release_module, "today_utc", lambda: datetime.date(2026, 12, 18))
    assert publication_date(CONFIG) == datetime.date(2026, 12, 18)
    assert publication_date(CONFIG, ["/archive/lab/session-3.mp4", "2026-11-02", "2026-11-02T09:14:00"]) == datetime.date(2026, 12, 18)
    with caplog.at_level(logging.WARNING, logger="anonymizer.package.release"):
        for withheld in (["2026-12-18"], ["2026-12-18T09:14:00"], ["2026:12:18 09:14:00"], ["VID_20261218_091400"]):
            assert publication_date(CONFIG, withheld) is None, withheld
    assert caplog.text.count("states no publication date") == 4 and "date_published" in caplog.text
    dated = CONFIG.model_copy(update={"date_published": datetime.date(2027, 1, 5)})
    assert publication_date(dated, ["2026-12-18"]) == datetime.date(2027, 1, 5)

    work = built.parents[2] / "work"
    sessions = [s for k in range(3) for s in packaged_sessions(work / f"package-{k}", {})]
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="anonymizer.package.release"):
        release = build_release(
            CONFIG, sessions, tmp_path / "release", build="build-dated", signing_key=KEY, date_published=publication_date(CONFIG)
        )
    assert "publication date" not in caplog.text
    assert json.loads((release / "croissant.json").read_text())["datePublished"] == "2026-12-18"
    issues = mlcroissant.Dataset(jsonld=str(release / "croissant.json")).metadata.issues
    assert not issues.errors and not issues.warnings, issues.report()
    assert "Published: 2026-12-18." in (release / "README.md").read_text()
    assert "Published: no date stated." in (built / "README.md").read_text()
    assert anonymizer.release.open(release).info()["date_published"] == "2026-12-18"
    assert verify_release(release) == []


def test_the_card_is_huggingface_hubs_with_task_categories_and_a_gated_access_form(built):
    from huggingface_hub import DatasetCard

    card = DatasetCard.load(built / "README.md")
    data = card.data.to_dict()
    assert data["task_categories"] == ["keypoint-detection", "other"] and data["license"] == "other"
    assert data["configs"][0]["data_files"][0]["path"] == "data/train-*.parquet"
    assert "identify" in data["extra_gated_prompt"]
    assert set(data["extra_gated_fields"].values()) == {"text", "checkbox"} and "Affiliation" in data["extra_gated_fields"]
    assert card.text.lstrip().startswith("# kids-motion (version 1.2.0)") and "Access to this dataset is gated" in card.text
    assert "pip install anonymizer-reader" in card.text and "no gravity-aligned world frame" in card.text


def test_an_ungated_card_has_no_access_form():
    from huggingface_hub import DatasetCard

    stats = ReleaseStats(
        body_model="anny", n_subjects=1, n_sessions=1, n_frames=10, seconds=1.0, fps=(10.0,), ages=(),
        pose_bones=("a",), keypoint_names=("k",), phenotype_labels=("age",), formats=(), waived={}, override_reason=None,
    )
    card = DatasetCard(render_card(PackageConfig(gated=False, license="cc-by-4.0"), stats))
    data = card.data.to_dict()
    assert "is not gated" in card.text and "extra_gated_fields" not in data and "license_link" not in data and data["license"] == "cc-by-4.0"


def test_phenotype_parameters_are_named_columns_of_the_frame_table(built, tmp_path):
    import datasets
    import pyarrow.parquet as pq

    table = pq.read_table(str(next((built / "data").glob("*.parquet"))))
    release = anonymizer.release.open(built)
    labels = release.sessions[0].phenotype_labels
    assert labels and all(f"phenotype_{label}" in table.column_names for label in labels)
    stacked = np.stack([table.column(f"phenotype_{label}").to_numpy() for label in labels], 1)
    np.testing.assert_array_equal(stacked, np.stack(table.column("phenotype").to_numpy(zero_copy_only=False)))
    loaded = datasets.load_dataset("parquet", data_dir=str(built / "data"), cache_dir=str(tmp_path / "hf"))["train"]
    assert loaded.features["phenotype_age"].dtype == "float32"
    fields = {f["name"] for f in json.loads((built / "croissant.json").read_text())["recordSet"][0]["field"]}
    assert {f"phenotype_{label}" for label in labels} <= fields


def test_the_card_states_the_run_facts_in_huggingface_hubs_card():
    """Known risks: the flags listed, "None" without any, "None known" without a full audit; the
    detector named by kind (and ONNX models by name)."""
    from huggingface_hub import DatasetCard

    stats = ReleaseStats(
        body_model="anny", n_subjects=1, n_sessions=1, n_frames=10, seconds=1.0, fps=(10.0,), ages=(),
        pose_bones=("a",), keypoint_names=("k",), phenotype_labels=("age",), formats=(), waived={}, override_reason=None,
    )
    flag = "the age_band mitigation raised re-identification from shape: top-1 0.75 -> 1.00, chance 0.25"

    def risks(facts: RunFacts) -> str:
        text = DatasetCard(render_card(PackageConfig(), ReleaseStats(**{**stats.__dict__, "facts": facts}))).text
        return " ".join(text.split("## Known risks flagged by the audit\n", 1)[1].split("\n## ", 1)[0].split())

    assert risks(RunFacts(audit_flags=(flag,))) == f"The audit report (`anonymizer audit`) flags: - {flag}"
    assert risks(RunFacts(audit_flags=())).startswith("None: ")
    assert risks(RunFacts()).startswith("None known: ")
    off = risks(RunFacts(audit_flags=(flag,), switched_off=(("reidentification", "one clip"),)))
    assert flag in off and "switched off by the steward (reidentification: one clip)" in off
    blazepose = render_card(PackageConfig(), ReleaseStats(**{**stats.__dict__, "facts": RunFacts(detector="mediapipe-blazepose")}))
    onnx = render_card(PackageConfig(), ReleaseStats(**{**stats.__dict__, "facts": RunFacts(detector="onnx-topdown", detector_models=("rtmdet", "vitpose-b"))}))
    assert "2D keypoints from MediaPipe BlazePose" in " ".join(blazepose.split()) and "vitpose" not in blazepose
    assert "person detector `rtmdet`, pose model `vitpose-b`" in onnx and "BlazePose" not in onnx
