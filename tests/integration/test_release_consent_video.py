"""Only the released people reach a release, and a release never shares a file with the work area.

One short synthetic clip (anonymizer.demo.scene): a consented 6-year-old stands on the left,
an adult without consent on the right. The whole pipeline runs with real components; the roster
says the child has consent and the adult has not, so the gate releases the child alone. Then:

- the released ``clips/<clip>/mesh.mp4``, re-detected with the MediaPipe detector, holds the child
  and nobody else, and the adult's true box holds no mesh pixel (while the work render, which
  draws every fitted track for the audit, does show the adult there);
- released files are copies: editing one leaves the work output as sealed;
- a same-size edit of sealed work outputs is found at the next run, which rebuilds exactly those
  stages, and the release verifies.
"""

from __future__ import annotations

import logging
import os
from pathlib import Path

import numpy as np
import pytest

from anonymizer.core.artifacts import MANIFEST_NAME, StageManifest, StageStore
from anonymizer.core.hashing import sha256_file
from anonymizer.package.config import PackageConfig
from anonymizer.package.release import verify_release
from anonymizer.audit.config import AuditConfig, GateConfig, SwitchableGate
from anonymizer.pipeline.config import ExecutorConfig, PipelineConfig
from anonymizer.pipeline.runner import WORK_DIR, run_pipeline
from anonymizer.render.video import read_video_frames

SECRET = b"release-consent-secret-0123456789"
WIDTH, HEIGHT, FPS, N_FRAMES = 480, 360, 25.0, 10
CHILD, ADULT = 0, 1  # walker indices
# The mesh video's background is exactly background_rgb before encoding; H.264 moves it a little.
BACKGROUND_TOLERANCE = 12

pytestmark = pytest.mark.slow


def _box_iou(a, b) -> float:
    ix = max(0.0, min(a[2], b[2]) - max(a[0], b[0]))
    iy = max(0.0, min(a[3], b[3]) - max(a[1], b[1]))
    inter = ix * iy
    return inter / ((a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter)


def _pixels(frame: np.ndarray, box) -> np.ndarray:
    x0, y0, x1, y1 = (int(round(v)) for v in box)
    return frame[max(y0, 0):y1, max(x0, 0):x1].reshape(-1, 3).astype(int)


def _mesh_pixels(frame: np.ndarray, box, background: np.ndarray) -> int:
    """Pixels of ``box`` that differ from the plain background: mesh pixels."""
    return int((np.abs(_pixels(frame, box) - background).max(axis=1) > BACKGROUND_TOLERANCE).sum())


def _scene(private: Path) -> tuple[Path, list[list[tuple[float, float, float, float]]]]:
    from anonymizer.demo.scene import SceneSynth, Walker
    from anonymizer.render.video import H264Writer

    walkers = [
        Walker(age_years=6.0, start=(-0.9, 3.2), yaw_deg=15, seed=1),
        Walker(age_years=35.0, start=(1.0, 3.8), yaw_deg=-15, gender=0.1, seed=3),
    ]
    source = private / "family-visit.mp4"
    boxes = []
    with SceneSynth(walkers, width=WIDTH, height=HEIGHT, fps=FPS) as synth, H264Writer(source, WIDTH, HEIGHT, FPS) as writer:
        for frame in synth.frames(N_FRAMES):
            writer.write(frame.image)
            boxes.append([p.box for p in sorted(frame.people, key=lambda p: p.person)])
    return source, boxes


def _roster_cues(private: Path, out: Path):
    """The steward's roster (child consented, mother not) and, once the tracker has run, the
    clip's override naming the left track the child and the right one the mother."""
    from anonymizer.fit.stage import make_fit_cues
    from anonymizer.track.stage import TrackOutput

    roster = private / "roster.csv"
    roster.write_text("label,role,age_months,sex,height_cm,consent\nKID,child,72,,,yes\nMOTHER,adult,420,f,,no\n")
    overrides = private / "overrides"
    overrides.mkdir()
    cues_for = make_fit_cues(None, roster, overrides)

    def cues(clip_id: str):
        override = overrides / f"{clip_id}.toml"
        if not override.exists():
            (track_dir,) = (d for d in (out / WORK_DIR / "track").iterdir() if d.is_dir() and "." not in d.name)
            centres: dict[int, list[float]] = {}
            for frame in TrackOutput.open(track_dir).frames():
                for p in frame.persons:
                    centres.setdefault(p.track_id, []).append((p.person.box[0] + p.person.box[2]) / 2)
            # The two longest tracks are the two people; shorter ones stay unassigned (refused).
            longest = sorted(centres, key=lambda t: -len(centres[t]))[:2]
            left, right = sorted(longest, key=lambda t: np.mean(centres[t]))
            override.write_text(
                f'clip = "{clip_id}"\n[[track]]\nid = {left}\nsubject = "KID"\n[[track]]\nid = {right}\nsubject = "MOTHER"\n'
            )
        return cues_for(clip_id)

    return cues


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    root = tmp_path_factory.mktemp("consent-video")
    private = root / "private"
    private.mkdir()
    out = root / "out"
    source, boxes = _scene(private)
    gates = GateConfig(switched_off={
        SwitchableGate.ACTION_PRESERVATION: "this test checks who reaches the release; no model describes the clip",
        SwitchableGate.REIDENTIFICATION: "one clip: nobody to link across clips",
    })
    config = PipelineConfig(
        executor=ExecutorConfig(kind="inline"), audit=AuditConfig(gates=gates), package=PackageConfig(usd=False, bvh=False, gltf=False)
    )
    cues = _roster_cues(private, out)
    result = run_pipeline(config, [source], out, private, SECRET, fit_cues=cues)
    assert result.failures == [], result.failures
    (clip_id,) = result.keys
    (release,) = result.release_dir.glob("*/*")
    return {"out": out, "private": private, "source": source, "boxes": boxes, "config": config, "cues": cues,
            "result": result, "clip_id": clip_id, "release": release, "store": StageStore(out / WORK_DIR)}


def test_the_gate_releases_the_child_alone(run):
    import json

    from anonymizer.package.stage import PackageOutput

    keys = run["result"].keys[run["clip_id"]]
    gate = PackageOutput.open(run["store"].path("package", keys["package"])).decisions()
    released = [d for d in gate if d.released]
    assert len(released) == 1 and len(gate) >= 2
    manifest = json.loads((run["release"] / MANIFEST_NAME).read_text())
    assert manifest["subjects"] == [released[0].subject_id]


def test_the_released_video_shows_the_child_and_nobody_else(run):
    from anonymizer.detect.config import MediaPipeConfig
    from anonymizer.detect.mediapipe_tasks import MediaPipePoseDetector

    keys = run["result"].keys[run["clip_id"]]
    background = np.round(np.array(run["config"].render.background_rgb) * 255).astype(int)
    released = list(read_video_frames(run["release"] / "clips" / run["clip_id"] / "mesh.mp4"))
    rendered = list(read_video_frames(run["store"].path("render", keys["render"]) / "mesh.mp4"))
    assert len(released) == len(rendered) == N_FRAMES
    found_child = 0
    with MediaPipePoseDetector(MediaPipeConfig()) as detector:
        for index, (frame, work_frame, boxes) in enumerate(zip(released, rendered, run["boxes"])):
            child_box, adult_box = boxes[CHILD], boxes[ADULT]
            assert _box_iou(child_box, adult_box) == 0.0  # the scene keeps them apart
            # The work render draws the adult (the audit checks every track); the release must not.
            assert _mesh_pixels(work_frame, adult_box, background) > 200, f"frame {index}: the adult was not fitted"
            assert _mesh_pixels(frame, adult_box, background) == 0, f"frame {index}: mesh pixels where the adult stands"
            assert _mesh_pixels(frame, child_box, background) > 200, f"frame {index}: no child mesh"
            # Nothing but the child's mesh anywhere: outside the child's box the frame is background.
            outside = frame.copy().astype(int)
            x0, y0, x1, y1 = (int(round(v)) for v in child_box)
            outside[max(y0 - 4, 0):y1 + 4, max(x0 - 4, 0):x1 + 4] = background
            assert int((np.abs(outside - background).max(axis=2) > BACKGROUND_TOLERANCE).sum()) == 0, f"frame {index}"
            # Everyone the detector finds is the child (now and then it reports the child twice,
            # a nested box of the same person, as on source frames).
            people = detector.detect(frame)
            boxes_found = [tuple(round(v) for v in p.box) for p in people]
            assert all(_box_iou(p.box, child_box) > 0.4 for p in people), f"frame {index}: {boxes_found}, child at {child_box}"
            found_child += bool(people)
    assert found_child >= N_FRAMES - 2  # the child's mesh is a person to the detector, frame after frame


def test_release_files_are_copies_and_damaged_work_outputs_are_rebuilt(run, caplog):
    out, store, release = run["out"], run["store"], run["release"]
    keys = run["result"].keys[run["clip_id"]]
    work_files = {p: sha256_file(p) for p in (out / WORK_DIR).rglob("*") if p.is_file()}
    work_inodes = {os.stat(p).st_ino for p in work_files}
    released = [p for p in release.rglob("*") if p.is_file()]
    assert not {os.stat(p).st_ino for p in released} & work_inodes
    assert all(os.stat(p).st_nlink == 1 for p in released)

    # An edit of a released file stays in the release.
    (shard,) = release.glob("subjects/*/*.mcap")
    original = shard.read_bytes()
    shard.write_bytes(original[:100] + bytes([original[100] ^ 0xFF]) + original[101:])
    assert {p: sha256_file(p) for p in work_files} == work_files
    assert all(store.load(stage, key) is not None for stage, key in keys.items())
    shard.write_bytes(original)

    # Same-size damage of two sealed work outputs: the next run rebuilds those stages alone.
    damaged = [store.path("render", keys["render"]) / "mesh.mp4", next(store.path("package", keys["package"]).glob("subjects/*/*.mcap"))]
    for path in damaged:
        data = bytearray(path.read_bytes())
        data[len(data) // 2] ^= 0xFF
        path.write_bytes(bytes(data))
    with caplog.at_level(logging.WARNING, logger="anonymizer.core.artifacts"):
        again = run_pipeline(run["config"], [run["source"]], out, run["private"], SECRET, fit_cues=run["cues"])
    assert again.failures == []
    assert {stage: stats.ran for stage, stats in again.stages.items()} == {
        "ingest": 0, "keypoints": 0, "track": 0, "fit": 0, "shapes": 0, "render": 1, "audit": 0, "package": 1,
    }
    for stage, path in zip(("render", "package"), damaged):
        folder = store.path(stage, keys[stage])
        assert f"{stage}/{keys[stage]} is damaged ({path.relative_to(folder).as_posix()}: sha256 differs" in caplog.text
        manifest = StageManifest.model_validate_json((folder / MANIFEST_NAME).read_text())
        (entry,) = [e for e in manifest.files if folder / e.path == path]
        assert sha256_file(path) == entry.sha256
    assert all(store.load(stage, key) is not None for stage, key in again.keys[run["clip_id"]].items())
    assert verify_release(out / "release") == []
