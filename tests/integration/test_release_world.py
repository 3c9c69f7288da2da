"""The whole pipeline with a calibrated camera: the release states the gravity-aligned world frame.

The synthetic clip's camera is a metre above the floor, pitched 8 degrees down; the steward's
calibration says so. The fit keeps the floor, the package stage turns it into the session's
world frame, and the release's files and reader hand the motion out in it.
"""

from __future__ import annotations

import numpy as np
import pytest

from anonymizer.demo.job import demo_config, write_demo_roster
from anonymizer.demo.synth import CAMERA_HEIGHT_M, SynthSpec, synth_calibration, synthesize_clip
from anonymizer.pipeline.config import ExecutorConfig, PipelineConfig
from anonymizer.pipeline.runner import run_pipeline

SECRET = b"integration-test-secret-0123456789"

pytestmark = pytest.mark.slow


def test_a_calibrated_camera_gives_the_release_a_world_frame(tmp_path):
    import anonymizer.release
    from anonymizer.fit.stage import FitCues

    private = tmp_path / "private"
    source = private / "clips" / "walk.mp4"
    source.parent.mkdir(parents=True)
    spec = SynthSpec(action="walk", seconds=0.8, fps=25, width=480, height=360)
    synthesize_clip(spec, source, private / "truth.json")
    calibration = synth_calibration(spec)
    roster_cues = write_demo_roster(private, source, SECRET, spec)

    def cues(clip_id: str) -> FitCues:
        base = roster_cues(clip_id)
        return FitCues(calibration=calibration, roster=base.roster, overrides=base.overrides)

    config = demo_config(PipelineConfig(executor=ExecutorConfig(kind="inline")))
    result = run_pipeline(config, [source], tmp_path / "out", private, SECRET, fit_cues=cues)
    assert result.failures == [] and result.released is not None
    (session,) = anonymizer.release.open(result.released).sessions
    assert session.coordinate_frames == ("camera", "world") and session.world_absent is None
    world = session.world.world_from_camera
    # The camera stands a metre above the floor, and the calibration's gravity is the world's -z.
    assert world[2, 3] == pytest.approx(CAMERA_HEIGHT_M, abs=1e-6)
    gravity_camera = np.asarray(calibration.rotation) @ (-np.asarray(calibration.floor_normal, float))
    np.testing.assert_allclose(world[:3, :3] @ gravity_camera, [0.0, 0.0, -1.0], atol=1e-9)
    a = session.arrays(["transl_world", "joints3d_world", "has_world"])
    assert a["has_world"].all()
    np.testing.assert_allclose(a["transl_world"][0, :2], 0.0, atol=1e-5)  # origin under the first root
    # The child walks on the calibrated floor: its lowest foot point stands on z = 0, to the fit's
    # accuracy (about 2 cm here, 10 cm in the first frames the track starts on); a wrong frame puts
    # the feet a metre off, or tilts them away along the walk.
    names = list(session.subject.keypoint_names)
    feet = [names.index(n) for n in names if n.endswith(("ankle", "heel", "toe"))]
    lowest = a["joints3d_world"][:, feet, 2].min(axis=1)
    assert abs(float(np.median(lowest))) < 0.05 and np.abs(lowest).max() < 0.15, lowest
