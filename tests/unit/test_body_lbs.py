"""Linear-blend-skinning kernels against hand-computed values, float64 gradcheck, device parity."""

from __future__ import annotations

import math

import pytest
import torch

from anonymizer.body.lbs import (
    articulate,
    batch_rodrigues,
    blend_shapes,
    kinematic_chain,
    linear_blend_skinning,
    pose_blend_shapes,
    pose_feature,
    regress_joints,
)

F64 = torch.float64


def rot_z(angle: float) -> torch.Tensor:
    c, s = math.cos(angle), math.sin(angle)
    return torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]], dtype=F64)


def test_blend_shapes_and_joint_regression_by_hand():
    directions = torch.zeros(2, 3, 2, dtype=F64)
    directions[0, 0, 0] = 1.0  # coefficient 0 moves vertex 0 along x
    directions[1, 2, 1] = -2.0  # coefficient 1 moves vertex 1 along -z, twice
    offsets = blend_shapes(torch.tensor([[0.5, 0.25]], dtype=F64), directions)
    assert torch.equal(offsets, torch.tensor([[[0.5, 0.0, 0.0], [0.0, 0.0, -0.5]]], dtype=F64))

    vertices = torch.tensor([[[0.0, 0.0, 0.0], [2.0, 4.0, 6.0]]], dtype=F64)
    regressor = torch.tensor([[0.5, 0.5], [0.0, 1.0]], dtype=F64)
    assert torch.equal(regress_joints(regressor, vertices), torch.tensor([[[1.0, 2.0, 3.0], [2.0, 4.0, 6.0]]], dtype=F64))


def test_pose_feature_is_zero_at_rest_and_skips_the_root():
    rotmats = torch.eye(3, dtype=F64).repeat(1, 3, 1, 1)
    rotmats[0, 0] = rot_z(0.7)  # the root does not enter the feature
    assert torch.equal(pose_feature(rotmats), torch.zeros(1, 18, dtype=F64))
    rotmats[0, 2] = rot_z(math.pi / 2)
    feature = pose_feature(rotmats)
    expected = (rot_z(math.pi / 2) - torch.eye(3, dtype=F64)).flatten()
    assert torch.allclose(feature[0, 9:], expected, atol=1e-15) and torch.equal(feature[0, :9], torch.zeros(9, dtype=F64))

    posedirs = torch.zeros(1, 3, 18, dtype=F64)
    posedirs[0, 1, 9] = 2.0  # y offset from the first entry of joint 2's (R - I), cos - 1 = -1 here
    assert torch.allclose(pose_blend_shapes(rotmats, posedirs), torch.tensor([[[0.0, -2.0, 0.0]]], dtype=F64), atol=1e-15)


def test_two_bone_chain_by_hand():
    # Three joints on the x axis: root at (1, 1, 0), then 1 m and 2 m along x.
    rest = torch.tensor([[[1.0, 1.0, 0.0], [2.0, 1.0, 0.0], [3.0, 1.0, 0.0]]], dtype=F64)
    parents = (-1, 0, 1)
    eye = torch.eye(3, dtype=F64)

    # Elbow (joint 1) bent 90 degrees about z: the tip swings from (3, 1) to (2, 2).
    rotmats = torch.stack([eye, rot_z(math.pi / 2), eye])[None]
    posed, skin = kinematic_chain(rotmats, rest, parents)
    assert torch.allclose(posed[0], torch.tensor([[1.0, 1.0, 0.0], [2.0, 1.0, 0.0], [2.0, 2.0, 0.0]], dtype=F64), atol=1e-12)
    # A point halfway along the second bone, skinned to joint 1, lands halfway up.
    point = torch.tensor([[[2.5, 1.0, 0.0]]], dtype=F64)
    one_hot = torch.tensor([[0.0, 1.0, 0.0]], dtype=F64)
    assert torch.allclose(linear_blend_skinning(point, one_hot, skin), torch.tensor([[[2.0, 1.5, 0.0]]], dtype=F64), atol=1e-12)
    # The root's transform is the identity: points skinned to it do not move.
    assert torch.allclose(skin[0, 0], torch.eye(4, dtype=F64), atol=1e-15)

    # Root turned 90 degrees about z too: it rotates about its own rest location, (1, 1).
    rotmats = torch.stack([rot_z(math.pi / 2), rot_z(math.pi / 2), eye])[None]
    posed, _ = kinematic_chain(rotmats, rest, parents)
    assert torch.allclose(posed[0], torch.tensor([[1.0, 1.0, 0.0], [1.0, 2.0, 0.0], [0.0, 2.0, 0.0]], dtype=F64), atol=1e-12)


def test_blended_transforms_average_their_motion():
    point = torch.tensor([[[1.0, 0.0, 0.0]]], dtype=F64)
    shift = torch.eye(4, dtype=F64).repeat(1, 2, 1, 1)
    shift[0, 1, :3, 3] = torch.tensor([0.0, 2.0, 0.0], dtype=F64)
    out = linear_blend_skinning(point, torch.tensor([[0.25, 0.75]], dtype=F64), shift)
    assert torch.allclose(out, torch.tensor([[[1.0, 1.5, 0.0]]], dtype=F64))


def test_articulate_applies_pose_correctives_before_skinning():
    rest = torch.tensor([[[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]]], dtype=F64)
    rotmats = torch.stack([torch.eye(3, dtype=F64), rot_z(math.pi / 2)])[None]
    point = torch.tensor([[[2.0, 0.0, 0.0]]], dtype=F64)
    weights = torch.tensor([[0.0, 1.0]], dtype=F64)
    posedirs = torch.zeros(1, 3, 9, dtype=F64)
    posedirs[0, 0, 0] = -1.0  # feature entry (R - I)[0, 0] = -1 here, so the point moves +1 m along x first
    points, joints = articulate(point, rest, rotmats, (-1, 0), weights, posedirs)
    # Corrected rest point (3, 0, 0) rotated about (1, 0, 0) by 90 degrees -> (1, 2, 0).
    assert torch.allclose(points, torch.tensor([[[1.0, 2.0, 0.0]]], dtype=F64), atol=1e-12)
    assert torch.allclose(joints, rest, atol=1e-15)


def test_batch_rodrigues_matches_a_known_rotation():
    rotvec = torch.tensor([[0.0, 0.0, math.pi / 2]], dtype=F64)
    assert torch.allclose(batch_rodrigues(rotvec)[0], rot_z(math.pi / 2), atol=1e-12)


def test_kernels_gradcheck_float64():
    gen = torch.Generator().manual_seed(0)
    parents = (-1, 0, 1, 1, 3)
    rotvecs = (0.5 * torch.randn(2, 5, 3, generator=gen, dtype=F64)).requires_grad_(True)
    rest_joints = torch.randn(1, 5, 3, generator=gen, dtype=F64).requires_grad_(True)
    points = torch.randn(1, 7, 3, generator=gen, dtype=F64).requires_grad_(True)
    weights = torch.softmax(torch.randn(7, 5, generator=gen, dtype=F64), dim=1)
    posedirs = 0.1 * torch.randn(7, 3, 36, generator=gen, dtype=F64)

    def forward(rv, rj, pts):
        return articulate(pts, rj, batch_rodrigues(rv), parents, weights, posedirs)

    assert torch.autograd.gradcheck(forward, (rotvecs, rest_joints, points))

    coeffs = torch.randn(2, 4, generator=gen, dtype=F64).requires_grad_(True)
    dirs = torch.randn(7, 3, 4, generator=gen, dtype=F64)
    assert torch.autograd.gradcheck(lambda c: blend_shapes(c, dirs), (coeffs,))


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_kernels_cuda_match_cpu():
    gen = torch.Generator().manual_seed(1)
    parents = (-1, 0, 1, 1, 3)
    rotmats = batch_rodrigues(0.5 * torch.randn(3, 5, 3, generator=gen, dtype=F64))
    rest_joints = torch.randn(1, 5, 3, generator=gen, dtype=F64)
    points = torch.randn(1, 7, 3, generator=gen, dtype=F64)
    weights = torch.softmax(torch.randn(7, 5, generator=gen, dtype=F64), dim=1)
    posedirs = 0.1 * torch.randn(7, 3, 36, generator=gen, dtype=F64)
    cpu = articulate(points, rest_joints, rotmats, parents, weights, posedirs)
    cuda = articulate(*(t.cuda() for t in (points, rest_joints, rotmats)), parents, weights.cuda(), posedirs.cuda())
    for a, b in zip(cpu, cuda):
        assert torch.allclose(a, b.cpu(), atol=1e-12)


def test_regressed_keypoints_of_several_rest_shapes_in_one_batch():
    """One rest shape per frame (several subjects in one batch) poses each frame with its own
    shape: the first row's shape once served every frame."""
    from anonymizer.body.kernels import dense_lbs, regressed_lbs

    torch.manual_seed(0)
    s, j, k, b = 12, 4, 3, 5
    rest = torch.randn(b, s, 3, dtype=torch.float64)
    weights = torch.rand(s, j, dtype=torch.float64)
    weights = weights / weights.sum(1, keepdim=True)
    regressor = torch.rand(k, s, dtype=torch.float64)
    regressor = regressor / regressor.sum(1, keepdim=True)
    transforms = torch.eye(4, dtype=torch.float64).repeat(b, j, 1, 1)
    transforms[..., :3, 3] = torch.randn(b, j, 3, dtype=torch.float64)
    batched = regressed_lbs(rest, weights, regressor, transforms)
    for i in range(b):
        one = regressed_lbs(rest[i : i + 1], weights, regressor, transforms[i : i + 1])
        skinned = torch.einsum("ks,bsd->bkd", regressor, dense_lbs(rest[i : i + 1], weights, transforms[i : i + 1]))
        torch.testing.assert_close(batched[i : i + 1], one)
        torch.testing.assert_close(batched[i : i + 1], skinned)
