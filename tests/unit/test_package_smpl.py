"""SMPL-A fits in the skeleton formats, checked against SMPL-A's own forward.

The model is the synthetic SMPL-format one (SMPL's exact layout: 6,890 vertices, 24 joints, 207
pose correctives). Each file is read back the way a downstream tool would: UsdSkel deforms the
USD stage (blend shapes, then skinning), pygltflib reads the GLB and a plain numpy pass applies
its morph targets and skin, and an independent forward-kinematics pass reads the BVH.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch
from pxr import Usd, UsdGeom, UsdSkel
from scipy.spatial.transform import Rotation

from anonymizer.body.registry import load_body_model
from anonymizer.body.smpl import SMPL_JOINT_NAMES
from synthetic_smpl import write_synthetic_smpl
from anonymizer.core.errors import StageError
from anonymizer.package.bvh import SessionBvhWriter, read_bvh, verify_bvh
from anonymizer.package.gltf import SessionGltfWriter, verify_glb
from anonymizer.package.rig import CV_TO_Y_UP, SMPL_POSE_FEATURES, SkeletonRig
from anonymizer.demo.sessions import synthetic_batches, synthetic_session
from anonymizer.package.usd_shard import SessionUsdWriter, skinned_points, validate_usd

from format_reference import bvh_joint_positions, gltf_skinned_points

N_FRAMES = 24
FPS = 25.0
FIRST = 3
SHAPE = {**{f"beta{i}": 0.3 * (-1) ** i * (1 + i % 3) for i in range(10)}, "alpha": 0.8}
# Vertex error against SMPL-A of the synthetic model over this test's 24 frames (max / mean mm):
# no correctives 13.5 / 4.9, 8 components 12.1 / 1.0, 32: 10.0 / 0.59, 64: 6.2 / 0.11, 128 and
# all 207: < 1e-6 (its posedirs have rank 128). The bounds sit a little above those figures. Real
# SMPL posedirs differ, so a release built with fewer components should measure its own.
PCA_COMPONENTS = 32
PCA_MAX_MM, PCA_MEAN_MM = 11.0, 0.7


@pytest.fixture(scope="module")
def body(tmp_path_factory):
    files = write_synthetic_smpl(tmp_path_factory.mktemp("smpl"))
    return load_body_model(
        "smpl-a", model_path=files.model_path, kid_template_path=files.kid_template_path, dtype=torch.float64
    )


@pytest.fixture(scope="module")
def info():
    session = synthetic_session(N_FRAMES, first_frame=FIRST, fps=FPS, pose_bones=SMPL_JOINT_NAMES[1:], phenotype=SHAPE)
    return replace(session, body_model="smpl-a")


@pytest.fixture(scope="module")
def frames(info):
    return next(synthetic_batches(info, batch_size=N_FRAMES))


@pytest.fixture(scope="module")
def rig(body, info):
    return SkeletonRig.from_smpl(body, info.phenotype, info.pose_bones)


def _smpl(body, frames, index: int) -> dict[str, np.ndarray]:
    """SMPL-A's own vertices and joints of one frame (OpenCV camera frame), metres."""
    shape = torch.tensor([[SHAPE[k] for k in body.shape_labels]], dtype=torch.float64)
    args = [torch.tensor(getattr(frames, n)[index:index + 1]) for n in ("global_orient", "transl", "body_pose")]
    out = body.pose(shape, *args, vertices=True)
    return {"vertices": out.vertices[0].numpy(), "joints": out.joints[0].numpy()}


def _write(writer_type, path, info, rig, **kwargs):
    with writer_type(path, info, rig, **kwargs) as writer:
        for batch in synthetic_batches(info, batch_size=10):
            writer.write(batch)
    return writer


def _y_up(points: np.ndarray) -> np.ndarray:
    return points @ CV_TO_Y_UP[:3, :3].T


def test_rig_reproduces_smpl_a_exactly(body, frames, rig):
    assert rig.n_blend_shapes == SMPL_POSE_FEATURES
    assert rig.skin_weights.shape[1] == int((body._weights.numpy() > 0).sum(1).max())
    local = rig.local_transforms(frames.global_orient[:4], frames.transl[:4], frames.body_pose[:4])
    world = rig.world_transforms(local)
    verts = rig.skin(world, rig.blend_weights(frames.body_pose[:4]))
    for i in range(4):
        expected = _smpl(body, frames, i)
        np.testing.assert_allclose(world[i, :, :3, 3], expected["joints"], atol=1e-10)
        np.testing.assert_allclose(verts[i], expected["vertices"], atol=1e-10)


def test_fewer_corrective_components_trade_size_for_a_stated_error(body, info, frames):
    errors = {}
    for components in (0, PCA_COMPONENTS, SMPL_POSE_FEATURES):
        rig = SkeletonRig.from_smpl(body, info.phenotype, info.pose_bones, components)
        local = rig.local_transforms(frames.global_orient, frames.transl, frames.body_pose)
        weights = rig.blend_weights(frames.body_pose) if components else None
        verts = rig.skin(rig.world_transforms(local), weights)
        expected = np.stack([_smpl(body, frames, i)["vertices"] for i in range(N_FRAMES)])
        errors[components] = np.linalg.norm(verts - expected, axis=-1) * 1000  # (T, V) mm
    assert errors[SMPL_POSE_FEATURES].max() < 1e-6
    assert errors[PCA_COMPONENTS].max() < PCA_MAX_MM and errors[PCA_COMPONENTS].mean() < PCA_MEAN_MM
    assert errors[PCA_COMPONENTS].mean() < errors[0].mean() / 5


def test_rig_refuses_a_partial_smpl_pose(body, info):
    with pytest.raises(StageError, match="poses all"):
        SkeletonRig.from_smpl(body, info.phenotype, info.pose_bones[:5])
    with pytest.raises(StageError, match="lacks"):
        SkeletonRig.from_smpl(body, {"beta0": 0.0}, info.pose_bones)


def test_usd_with_the_licensed_mesh_deforms_to_smpl_a(tmp_path, body, info, rig, frames):
    path = tmp_path / "session.usdz"
    _write(SessionUsdWriter, path, info, rig, clip_frames=7)
    assert validate_usd(path) == []
    stage = Usd.Stage.Open(str(path))
    mesh = stage.GetPrimAtPath("/Subject/Body")
    assert len(UsdSkel.BindingAPI(mesh).GetBlendShapesAttr().Get()) == SMPL_POSE_FEATURES
    assert stage.GetPrimAtPath("/Subject").GetCustomDataByKey("bodyModel") == "smpl-a"
    for index in (0, 8, N_FRAMES - 1):  # across clip boundaries
        expected = _y_up(_smpl(body, frames, index)["vertices"])
        np.testing.assert_allclose(skinned_points(path, FIRST + index), expected, atol=2e-5)


def test_usd_without_the_licensed_mesh_holds_skeleton_and_parameters(tmp_path, body, info, rig, frames):
    path = tmp_path / "session.usdz"
    _write(SessionUsdWriter, path, info, rig.without_mesh())
    assert validate_usd(path) == []
    stage = Usd.Stage.Open(str(path))
    assert not stage.GetPrimAtPath("/Subject/Body")
    assert not any(p.IsA(UsdSkel.BlendShape) or p.IsA(UsdGeom.Mesh) for p in stage.Traverse())
    root = stage.GetPrimAtPath("/Subject")
    assert root.GetCustomDataByKey("meshOmitted") is True
    assert dict(root.GetCustomDataByKey("bodyShape")) == pytest.approx(SHAPE)
    cache = UsdSkel.Cache()
    cache.Populate(UsdSkel.Root(root), Usd.TraverseInstanceProxies())
    query = cache.GetSkelQuery(UsdSkel.Skeleton(stage.GetPrimAtPath("/Subject/Skeleton")))
    for index in (0, 11):
        # World transforms include the SkelRoot's turn to Y up; USD matrices are row-vector.
        world = np.array(query.ComputeJointWorldTransforms(UsdGeom.XformCache(Usd.TimeCode(FIRST + index))))
        np.testing.assert_allclose(world[:, 3, :3], _y_up(_smpl(body, frames, index)["joints"]), atol=2e-5)
    # The stored rotations are the fit's own axis-angle, so the parameters come back exactly.
    rotations = np.array(UsdSkel.Animation(stage.GetPrimAtPath("/Subject/Motion")).GetRotationsAttr().Get(FIRST + 5))
    quat_xyzw = rotations  # GfQuatf's memory order: imaginary part, then real
    np.testing.assert_allclose(
        Rotation.from_quat(quat_xyzw[1:]).as_matrix(), Rotation.from_rotvec(frames.body_pose[5]).as_matrix(), atol=1e-6
    )


def test_gltf_with_the_licensed_mesh_morphs_and_skins_to_smpl_a(tmp_path, body, info, rig, frames):
    path = tmp_path / "session.glb"
    _write(SessionGltfWriter, path, info, rig)
    assert verify_glb(path, N_FRAMES) == []
    for index in (0, 13):
        expected = _y_up(_smpl(body, frames, index)["vertices"])
        np.testing.assert_allclose(gltf_skinned_points(path, index), expected, atol=2e-5)


def test_gltf_without_the_licensed_mesh_holds_the_skeleton_only(tmp_path, info, rig):
    import pygltflib

    path = tmp_path / "session.glb"
    _write(SessionGltfWriter, path, info, rig.without_mesh())
    assert verify_glb(path, N_FRAMES) == []
    gltf = pygltflib.GLTF2().load(str(path))
    assert not gltf.meshes and not gltf.skins
    subject = gltf.nodes[gltf.scenes[0].nodes[0]]
    assert subject.extras["bodyModel"] == "smpl-a" and subject.extras["meshOmitted"] is True
    assert {c.target.path for c in gltf.animations[0].channels} == {"translation", "rotation"}


def test_bvh_replays_smpl_a_joints(tmp_path, body, info, rig, frames):
    path = tmp_path / "session.bvh"
    _write(SessionBvhWriter, path, info, rig.without_mesh())
    data = read_bvh(path)
    assert data.names[0] == "pelvis" and set(data.names[1:]) == set(SMPL_JOINT_NAMES[1:])
    assert verify_bvh(path, N_FRAMES) == []
    index_of = {name: j for j, name in enumerate(SMPL_JOINT_NAMES)}
    for index in (0, 17):
        joints = _smpl(body, frames, index)["joints"]
        expected = _y_up(np.array([joints[index_of[n]] for n in data.names]))
        np.testing.assert_allclose(bvh_joint_positions(data, data.motion[index]), expected, atol=5e-6)


def test_the_stage_rigs_smpl_a_from_the_fit_configs_files(tmp_path, info):
    from types import SimpleNamespace

    from anonymizer.package.config import PackageConfig
    from anonymizer.package.stage import session_rig, write_session

    files = write_synthetic_smpl(tmp_path / "model")
    track = SimpleNamespace(body_model="smpl-a", subject_id=info.subject_id, phenotype=SHAPE, pose_bones=info.pose_bones)
    spec = SimpleNamespace(pipeline=SimpleNamespace(fit=SimpleNamespace(model_path=files.model_path, kid_template_path=None)))
    with pytest.raises(StageError, match="kid_template_path"):
        session_rig(track, PackageConfig(), spec, {})
    spec.pipeline.fit.kid_template_path = files.kid_template_path
    bodies: dict = {}
    rig = session_rig(track, PackageConfig(), spec, bodies)
    assert not rig.has_mesh and rig.n_blend_shapes == 0  # the licensed mesh stays out by default
    embedded = session_rig(track, PackageConfig(embed_licensed_mesh=True, pose_corrective_components=16), spec, bodies)
    assert embedded.has_mesh and embedded.n_blend_shapes == 16 and len(bodies) == 1

    document = write_session(info, synthetic_batches(info, batch_size=10), tmp_path / "out", PackageConfig(), rig)
    subject_dir = tmp_path / "out" / "subjects" / info.subject_id
    assert validate_usd(subject_dir / document.files["usd"], N_FRAMES) == []
    assert verify_glb(subject_dir / document.files["gltf"], N_FRAMES) == []
    assert verify_bvh(subject_dir / document.files["bvh"], N_FRAMES) == []


def test_an_smpl_a_release_without_the_licensed_mesh_verifies(tmp_path, info, rig):
    import pygltflib

    from anonymizer.package.assemble import packaged_sessions
    from anonymizer.package.config import PackageConfig
    from anonymizer.package.release import build_release, verify_release
    from anonymizer.package.signing import release_signing_key
    from anonymizer.package.stage import write_session

    config = PackageConfig(dataset_name="smpl-kids", include_mesh_video=False)
    write_session(info, synthetic_batches(info, batch_size=10), tmp_path / "work", config, rig.without_mesh())
    release = build_release(
        config, packaged_sessions(tmp_path / "work", {}), tmp_path / "release", build="b1",
        signing_key=release_signing_key(b"steward-secret-of-the-tests-0123456789"),
    )
    assert release is not None and verify_release(release) == []
    stage = Usd.Stage.Open(str(next(release.rglob("*.usdz"))))
    assert not any(p.IsA(UsdGeom.Mesh) or p.IsA(UsdSkel.BlendShape) for p in stage.Traverse())
    assert not pygltflib.GLTF2().load(str(next(release.rglob("*.glb")))).meshes
    assert "embed_licensed_mesh" in (release / "LICENSE.md").read_text() + (release / "README.md").read_text()
