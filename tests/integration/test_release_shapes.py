"""The shape mitigation reaches the release: what `anonymizer.release.open` reads back is the
generalised shape, and changing the mitigation re-renders and re-packages without refitting."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from anonymizer.audit.config import AuditConfig, GateConfig, Mitigation, ReidConfig, SwitchableGate
from anonymizer.shapes.mitigation import released_frames
from anonymizer.shapes.stage import ShapesOutput
from anonymizer.body.anny_model import AnnyBody
from anonymizer.demo.job import write_demo_roster
from anonymizer.demo.synth import SynthSpec, synthesize_clip
from anonymizer.fit.stage import load_fit
from anonymizer.package.config import PackageConfig
from anonymizer.package.mcap_shard import read_subject_message
from anonymizer.pipeline.config import ExecutorConfig, PipelineConfig
from anonymizer.pipeline.runner import WORK_DIR, run_pipeline
from anonymizer.pipeline.schemas import validate_record
import anonymizer.release

REPO = Path(__file__).resolve().parents[2]
SECRET = b"release-shapes-secret-0123456789"

pytestmark = pytest.mark.slow


def _float32(phenotype: dict[str, float]) -> tuple[float, ...]:
    return tuple(float(np.float32(v)) for v in phenotype.values())


def _config(mitigation: Mitigation) -> PipelineConfig:
    # USD is left out to keep the run short; MCAP, Parquet, BVH and glTF are written.
    return PipelineConfig(
        executor=ExecutorConfig(kind="inline"),
        audit=AuditConfig(
            reid=ReidConfig(mitigation=mitigation),
            # One clip and no model: the shapes are under test, not the two gates that need more.
            # The clip has 10 frames: joint-angle r over so few is noise (the fitted shape's fell
            # under the default 0.3, the age band's above), and the shapes are under test here.
            gates=GateConfig(min_angle_correlation=0.0, switched_off={
                SwitchableGate.ACTION_PRESERVATION: "no model describes the clip in this test",
                SwitchableGate.REIDENTIFICATION: "one clip: nobody to link across clips",
            }),
        ),
        package=PackageConfig(usd=False),
    )


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    root = tmp_path_factory.mktemp("release-shapes")
    private = root / "private"
    source = private / "child-wave.mp4"
    source.parent.mkdir(parents=True)
    spec = SynthSpec(action="wave", seconds=0.4, fps=25, width=320, height=240)
    synthesize_clip(spec, source, private / "truth.json")
    cues = write_demo_roster(private, source, SECRET, spec)
    out = root / "out"
    results = {}
    for name, mitigation in (("age_band", Mitigation.AGE_BAND), ("none", Mitigation.NONE), ("age_band_again", Mitigation.AGE_BAND)):
        result = run_pipeline(_config(mitigation), [source], out, private, SECRET, fit_cues=cues)
        assert result.failures == [], result.failures
        (clip_id,) = result.keys
        release_dir = next(result.release_dir.glob("*/*"))
        results[name] = {
            "keys": dict(result.keys[clip_id]),
            "stages": result.stages,
            "shapes": ShapesOutput.open(out / WORK_DIR / "shapes" / result.shapes_key).shapes(),
            "release": anonymizer.release.open(release_dir),
            "manifest": json.loads((release_dir / "manifest.json").read_text()),
            "card": (release_dir / "README.md").read_text(),
            "clip_id": clip_id,
        }
        # Read everything now: the next run swaps the release folder.
        session = next(iter(results[name]["release"].sessions))
        results[name]["phenotype"] = session.phenotype
        results[name]["height_m"] = session.document.height_m
        results[name]["age_years"] = session.document.age_years
        results[name]["arrays"] = session.arrays()
        results[name]["npz"] = session.motion()
        table = pq.read_table(sorted((release_dir / "data").glob("*.parquet")), columns=["phenotype", "subject_id"])
        results[name]["parquet_phenotypes"] = {tuple(p) for p in table.column("phenotype").to_pylist()}
        subject = read_subject_message(session.file("mcap"))
        results[name]["mcap_phenotype"] = dict(zip(subject.phenotype_labels, subject.phenotype))
    _, tracks, frames = load_fit(out / WORK_DIR / "fit" / results["none"]["keys"]["fit"])
    return {"results": results, "tracks": tracks, "frames": list(frames)}


def test_the_packaged_shape_is_the_generalised_one(runs):
    run = runs["results"]["age_band"]
    (track,) = [t for t in runs["tracks"] if t.track_id == 0]
    shape = run["shapes"].for_clip(run["clip_id"])[0]
    assert shape.generalised and shape.phenotype != track.phenotype
    assert run["phenotype"] == shape.phenotype  # the shard's phenotype, read back
    assert run["phenotype"] != track.phenotype
    assert run["height_m"] == shape.height_m and run["age_years"] == shape.age_years
    assert abs(shape.height_m - round(track.height_m / 0.05) * 0.05) < 0.005
    assert run["parquet_phenotypes"] == {_float32(shape.phenotype)}  # every row of the frame table (float32)
    assert run["mcap_phenotype"] == pytest.approx(shape.phenotype)
    records = [r for r in runs["frames"] if r.track_id == 0]
    expected = np.array([r.joints3d for r in released_frames(AnnyBody(), shape, records)])
    np.testing.assert_allclose(run["arrays"]["joints3d"], expected, atol=1e-5)
    assert not np.allclose(run["arrays"]["joints3d"], np.array([r.joints3d for r in records]), atol=1e-3)
    assert run["manifest"]["shape_mitigation"]["mitigation"] == "age_band"
    assert "generalised by age band" in run["card"]
    # The .npz names the age band the shape was generalised to, from the run's band edges.
    edges = run["manifest"]["shape_mitigation"]["age_bands_years"]
    low, high = run["npz"]["age_band_years"].tolist()
    assert [low, high] in [edges[i:i + 2] for i in range(len(edges) - 1)] and low <= shape.age_years < high
    assert float(run["npz"]["age_years"]) == shape.age_years and str(run["npz"]["gender"]) == "neutral"
    assert validate_record("released-shapes", run["shapes"].model_dump(mode="json"), REPO / "schemas") == []
    assert validate_record("release-manifest", run["manifest"], REPO / "schemas") == []


def test_mitigation_none_releases_the_fit(runs):
    run = runs["results"]["none"]
    (track,) = [t for t in runs["tracks"] if t.track_id == 0]
    assert run["phenotype"] == track.phenotype and run["height_m"] == track.height_m
    assert run["parquet_phenotypes"] == {_float32(track.phenotype)}
    records = [r for r in runs["frames"] if r.track_id == 0]
    np.testing.assert_array_equal(run["arrays"]["joints3d"], np.array([r.joints3d for r in records]))
    np.testing.assert_array_equal(run["arrays"]["transl"], np.array([r.transl for r in records]))
    assert run["manifest"]["shape_mitigation"]["mitigation"] == "none"
    assert "Shapes are not generalised" in run["card"]


def test_a_changed_mitigation_rekeys_render_and_package_but_not_the_fit(runs):
    band, none, again = (runs["results"][n] for n in ("age_band", "none", "age_band_again"))
    for stage in ("ingest", "keypoints", "track", "fit"):
        assert band["keys"][stage] == none["keys"][stage]
    for stage in ("render", "audit", "package"):
        assert band["keys"][stage] != none["keys"][stage]
    assert none["stages"]["fit"].ran == 0 and none["stages"]["render"].ran == 1 and none["stages"]["package"].ran == 1
    # Back to the first mitigation: every output is reused.
    assert again["keys"] == band["keys"]
    assert all(s.ran == 0 for s in again["stages"].values())
    assert again["phenotype"] == band["phenotype"]
