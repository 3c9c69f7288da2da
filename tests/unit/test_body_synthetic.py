"""The synthetic SMPL-format model loads through the real SMPL-A loader, in SMPL's layout."""

from __future__ import annotations

import numpy as np
import torch

from anonymizer.body.registry import load_body_model
from anonymizer.body.smpl import SMPL_KEYPOINT_VERTEX_IDS, SMPL_VERTEX_COUNT, read_smpl_model
from synthetic_smpl import ADULT_HEIGHT_M, write_synthetic_smpl
from anonymizer.core.records import KEYPOINT_NAMES

F64 = torch.float64


def test_synthetic_model_has_smpls_layout_and_sensible_keypoints(tmp_path):
    files = write_synthetic_smpl(tmp_path)
    data = read_smpl_model(files.model_path)
    assert data.v_template.shape == (SMPL_VERTEX_COUNT, 3) and data.posedirs.shape[2] == 207
    body = load_body_model("smpl-a", model_path=files.model_path, kid_template_path=files.kid_template_path, dtype=F64)
    adult, kid = torch.zeros(1, 11, dtype=F64), torch.zeros(1, 11, dtype=F64)
    kid[0, 10] = 1.0
    assert abs(float(body.height(adult)[0]) - ADULT_HEIGHT_M) < 0.03
    assert 0.85 < float(body.height(kid)[0]) < 1.1
    zero = torch.zeros(1, 3, dtype=F64)
    out = body.pose(adult, zero, zero, torch.zeros(1, 23, 3, dtype=F64), vertices=True)
    kp = dict(zip(KEYPOINT_NAMES, out.keypoints[0].numpy()))
    # SMPL's frame: y up, facing +z, the body's left at +x.
    assert kp["nose"][1] > kp["left_shoulder"][1] > kp["left_hip"][1] > kp["left_knee"][1] > kp["left_ankle"][1]
    assert kp["nose"][2] > kp["left_ear"][2] and kp["left_big_toe"][2] > kp["left_heel"][2]
    assert kp["left_wrist"][0] > 0.5 > -0.5 > kp["right_wrist"][0]
    for name, vid in SMPL_KEYPOINT_VERTEX_IDS.items():
        assert np.allclose(out.vertices[0, vid].numpy(), kp[name])
    # The same seed writes the same files.
    again = write_synthetic_smpl(tmp_path / "again")
    assert files.model_path.read_bytes() == again.model_path.read_bytes()
