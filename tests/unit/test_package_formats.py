"""Skeleton formats and the frame table against the body model itself.

Every skeleton format is checked the way a downstream tool would read it, with code that shares
nothing with the writer: UsdSkel skins the USD stage, an independent forward-kinematics pass
reads the BVH, pygltflib reads the GLB and a plain linear-blend skinning reproduces the mesh;
each must give anny's own vertices or joints. The Parquet shards are loaded by ``datasets``.
"""

from __future__ import annotations

import numpy as np
import pyarrow.parquet as pq
import pytest
import torch
from pxr import Usd, UsdGeom, UsdSkel

from anonymizer.body.anny_model import PHENOTYPE_LABELS, AnnyBody
from anonymizer.core.errors import StageError
from anonymizer.package.bvh import SessionBvhWriter, read_bvh, verify_bvh
from anonymizer.package.gltf import SessionGltfWriter, verify_glb
from anonymizer.package.parquet_shard import SessionParquetWriter, reshard, shard_name, verify_parquet
from anonymizer.package.rig import CV_TO_Y_UP, SkeletonRig
from anonymizer.package.session import FrameBatch
from anonymizer.demo.sessions import synthetic_batches, synthetic_session, with_ids
from anonymizer.package.usd_shard import SessionUsdWriter, skinned_points, validate_usd

from format_reference import bvh_joint_positions, gltf_accessor, gltf_skinned_points

N_FRAMES = 40
FPS = 25.0


@pytest.fixture(scope="module")
def body():
    return AnnyBody(dtype=torch.float64)


@pytest.fixture(scope="module")
def info():
    return synthetic_session(N_FRAMES, first_frame=2, fps=FPS)


@pytest.fixture(scope="module")
def rig(body, info):
    return SkeletonRig.from_anny(body, info.phenotype, info.pose_bones)


@pytest.fixture(scope="module")
def frames(info) -> FrameBatch:
    return next(synthetic_batches(info, batch_size=N_FRAMES))


def _anny(body, info, frames, index: int) -> dict[str, np.ndarray]:
    """anny's own vertices and bone poses of one frame (OpenCV camera frame)."""
    pheno = torch.tensor([[info.phenotype[k] for k in PHENOTYPE_LABELS]], dtype=torch.float64)
    args = [torch.tensor(getattr(frames, n)[index:index + 1]) for n in ("global_orient", "transl", "body_pose")]
    verts = body.pose(pheno, *args, vertices=True).vertices[0].numpy()
    deltas = body._delta_transforms(*args)
    _, poses = body._model.get_bone_transforms(deltas, body._rest(pheno)["rest_bone_poses"])
    return {"vertices": verts, "poses": poses[0].numpy()}


def _write(writer_type, path, info, batches, *args, **kwargs):
    with writer_type(path, info, *args, **kwargs) as writer:
        for batch in batches:
            writer.write(batch)
    return writer


def test_rig_reproduces_anny_forward_kinematics_and_skinning(body, info, rig, frames):
    local = rig.local_transforms(frames.global_orient[:3], frames.transl[:3], frames.body_pose[:3])
    world = rig.world_transforms(local)
    verts = rig.skin(world)
    for i in range(3):
        expected = _anny(body, info, frames, i)
        np.testing.assert_allclose(world[i], expected["poses"], atol=1e-10)
        np.testing.assert_allclose(verts[i], expected["vertices"], atol=1e-10)
    # Bones the fit does not pose keep their reference local transform in every frame.
    still = np.setdiff1d(np.arange(rig.n_joints), rig.animated)
    parent = world[:, rig.parents[still]]
    np.testing.assert_allclose(np.linalg.inv(parent) @ world[:, still], np.broadcast_to(rig.reference_local[still], parent.shape), atol=1e-10)


def test_rig_refuses_bones_the_body_model_lacks(body, info):
    with pytest.raises(StageError, match="not bones"):
        SkeletonRig.from_anny(body, info.phenotype, ("tail",))


def test_usdskel_shard_skins_to_the_body_model(tmp_path, body, info, rig, frames):
    path = tmp_path / "session.usdz"
    writer = _write(SessionUsdWriter, path, info, synthetic_batches(info, batch_size=16), rig)
    assert writer.entry.size == path.stat().st_size
    assert validate_usd(path) == []
    stage = Usd.Stage.Open(str(path))
    assert UsdGeom.GetStageMetersPerUnit(stage) == 1.0 and UsdGeom.GetStageUpAxis(stage) == UsdGeom.Tokens.y
    assert stage.GetTimeCodesPerSecond() == FPS
    assert (stage.GetStartTimeCode(), stage.GetEndTimeCode()) == (2, 2 + N_FRAMES - 1)
    animation = UsdSkel.Animation(stage.GetPrimAtPath("/Subject/Motion"))
    assert len(animation.GetJointsAttr().Get()) == len(info.pose_bones) + 1
    assert animation.GetRotationsAttr().GetNumTimeSamples() == N_FRAMES
    assert stage.GetPrimAtPath("/Subject").GetCustomDataByKey("meshOmitted") is False
    mesh = UsdGeom.Mesh(stage.GetPrimAtPath("/Subject/Body"))
    assert mesh.GetPointsAttr().GetNumTimeSamples() == 0  # the mesh is stored once
    for index in (0, 17, N_FRAMES - 1):
        expected = _anny(body, info, frames, index)["vertices"] @ CV_TO_Y_UP[:3, :3].T
        np.testing.assert_allclose(skinned_points(path, 2 + index), expected, atol=2e-5)


def test_usdskel_costs_well_under_a_kilobyte_per_frame(tmp_path, info, rig):
    short, long = with_ids(synthetic_session(50), "s1", "c1"), with_ids(synthetic_session(550), "s1", "c2")
    sizes = []
    for session in (short, long):
        path = tmp_path / f"{session.session_id}.usdz"
        _write(SessionUsdWriter, path, session, synthetic_batches(session), rig)
        sizes.append(path.stat().st_size)
    per_frame = (sizes[1] - sizes[0]) / 500
    assert 100 < per_frame < 1000, per_frame


def test_usd_package_splits_the_animation_into_value_clips(tmp_path, body, info, rig, frames):
    import zipfile

    from pxr import Sdf

    path = tmp_path / "session.usdz"
    _write(SessionUsdWriter, path, info, synthetic_batches(info, batch_size=16), rig, clip_frames=12)
    names = zipfile.ZipFile(path).namelist()
    assert names == ["session.usdc", "motion/manifest.usda"] + [f"motion/{k:05d}.usdc" for k in range(4)]
    assert not list(tmp_path.glob("*.parts")) and not list(tmp_path.glob("*.incomplete*"))
    assert validate_usd(path, N_FRAMES) == []
    assert "the session has 41" in " ".join(validate_usd(path, N_FRAMES + 1))
    stage = Usd.Stage.Open(str(path))
    rotations = UsdSkel.Animation(stage.GetPrimAtPath("/Subject/Motion")).GetRotationsAttr()
    assert rotations.GetTimeSamples() == [float(2 + i) for i in range(N_FRAMES)]
    for index in (11, 12, 35):  # either side of a clip boundary
        expected = _anny(body, info, frames, index)["vertices"] @ CV_TO_Y_UP[:3, :3].T
        np.testing.assert_allclose(skinned_points(path, 2 + index), expected, atol=2e-5)
    # A package that lost a clip: the stage still opens, the check names the missing part.
    parts = tmp_path / "parts"
    zipfile.ZipFile(path).extractall(parts)
    broken = tmp_path / "broken.usdz"
    writer = Sdf.ZipFileWriter.CreateNew(str(broken))
    for name in names:
        if name != "motion/00002.usdc":
            writer.AddFile(str(parts / name), name)
    writer.Save()
    assert any("motion/00002.usdc" in p and "does not resolve" in p for p in validate_usd(broken))


def test_validate_usd_reports_problems(tmp_path):
    assert validate_usd(tmp_path / "absent.usdc") == [f"{tmp_path / 'absent.usdc'}: missing"]
    garbage = tmp_path / "garbage.usda"
    garbage.write_text("#usda 1.0\n(\n  this is not usd\n")
    assert any("cannot open" in p or "garbage" in p for p in validate_usd(garbage))
    stage = Usd.Stage.CreateNew(str(tmp_path / "bare.usda"))
    UsdGeom.Xform.Define(stage, "/World")
    stage.GetRootLayer().Save()
    problems = validate_usd(tmp_path / "bare.usda")
    assert any("no default prim" in p for p in problems) and any("SkelRoot" in p for p in problems)


def test_bvh_replays_the_body_models_joints(tmp_path, body, info, rig, frames):
    path = tmp_path / "session.bvh"
    _write(SessionBvhWriter, path, info, synthetic_batches(info, batch_size=16), rig)
    data = read_bvh(path)
    assert data.names[0] == "root" and set(data.names[1:]) == set(info.pose_bones)
    assert data.motion.shape == (N_FRAMES, 6 + 3 * len(info.pose_bones))
    assert data.frame_time == pytest.approx(1 / FPS)
    index_of = {name: j for j, name in enumerate(rig.joint_names)}
    for index in (0, 23):
        poses = _anny(body, info, frames, index)["poses"]
        expected = np.array([poses[index_of[n], :3, 3] for n in data.names]) @ CV_TO_Y_UP[:3, :3].T
        np.testing.assert_allclose(bvh_joint_positions(data, data.motion[index]), expected, atol=5e-6)
    assert verify_bvh(path, N_FRAMES) == []
    assert "frames" in verify_bvh(path, N_FRAMES + 1)[0]
    text = path.read_text()
    path.write_text(text.replace("CHANNELS 3", "CHANNELS 2", 1))
    assert "invalid BVH" in verify_bvh(path)[0]


def test_gltf_skins_to_the_body_model(tmp_path, body, info, rig, frames):
    import pygltflib

    path = tmp_path / "session.glb"
    _write(SessionGltfWriter, path, info, synthetic_batches(info, batch_size=16), rig)
    assert verify_glb(path, N_FRAMES) == []
    assert not list(tmp_path.glob("*.parts"))
    gltf = pygltflib.GLTF2().load(str(path))
    index = 31
    times = gltf_accessor(gltf, gltf.animations[0].samplers[0].input)[:, 0]
    assert times[index] == pytest.approx((2 + index) / FPS)
    skinned = gltf_skinned_points(path, index)
    expected = _anny(body, info, frames, index)["vertices"] @ CV_TO_Y_UP[:3, :3].T
    np.testing.assert_allclose(skinned, expected, atol=2e-5)


def test_verify_glb_finds_structural_damage(tmp_path, info, rig):
    path = tmp_path / "session.glb"
    _write(SessionGltfWriter, path, info, synthetic_batches(info), rig)
    data = bytearray(path.read_bytes())
    data[8] ^= 0x01  # the total length in the header
    path.write_bytes(data)
    assert "invalid GLB" in verify_glb(path)[0]


def test_parquet_shards_load_with_datasets(tmp_path):
    import datasets

    sessions = [with_ids(synthetic_session(n), f"s{k}", f"c{k}") for k, n in enumerate((30, 50, 25))]
    parts = []
    for k, session in enumerate(sessions):
        part = tmp_path / "parts" / f"{k}.parquet"
        _write(SessionParquetWriter, part, session, synthetic_batches(session, batch_size=8, seed=k))
        parts.append(part)
    shards = reshard(parts, tmp_path / "release" / "data", rows_per_shard=40)
    assert [p.name for p in shards] == [shard_name("train", k, 3) for k in range(3)] == [
        "train-00000-of-00003.parquet", "train-00001-of-00003.parquet", "train-00002-of-00003.parquet",
    ]
    assert [pq.ParquetFile(str(p)).metadata.num_rows for p in shards] == [40, 40, 25]
    assert all(verify_parquet(p) == [] for p in shards)

    loaded = datasets.load_dataset(
        "parquet", data_files={"train": str(tmp_path / "release" / "data" / "train-*.parquet")},
        cache_dir=str(tmp_path / "hf-cache"),
    )["train"]
    assert loaded.num_rows == 105
    assert loaded.features["body_pose"].length == len(sessions[0].pose_bones)
    rows = loaded.with_format("numpy")[30:35]
    expected = next(synthetic_batches(sessions[1], batch_size=5, seed=1))
    assert list(rows["subject_id"]) == ["s1"] * 5
    np.testing.assert_array_equal(rows["body_pose"], expected.body_pose.astype(np.float32))
    np.testing.assert_array_equal(rows["frame"], expected.frame)
    # Which keypoints the fit saw, per frame: the synthetic legs are out of view now and then.
    np.testing.assert_array_equal(rows["joints_observed"], expected.joints_observed)
    assert expected.joints_observed.any() and not expected.joints_observed.all()


def test_parquet_page_checksums_catch_a_flipped_byte(tmp_path):
    session = synthetic_session(200)
    path = tmp_path / "part.parquet"
    _write(SessionParquetWriter, path, session, synthetic_batches(session))
    data = bytearray(path.read_bytes())
    data[len(data) // 3] ^= 0x10  # inside a data page
    path.write_bytes(data)
    assert verify_parquet(path) != []
