"""The MCAP scene holds the body mesh: one posed GLB per frame, the release's mesh, on the skeleton.

Decoded with the Foxglove schemas the file embeds (as Foxglove itself reads it), and checked
against the body model's own forward pass and the release's GLB, not against the writer's code.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch

from anonymizer.package.gltf import SessionGltfWriter, read_accessor, read_glb
from anonymizer.package.mcap_shard import TOPIC_MESH, TOPIC_SCENE, SessionMcapWriter, frame_time_ns, iter_decoded, verify_session_mcap
from anonymizer.package.scene_mesh import FOXGLOVE_GLTF_TURN, MEDIA_TYPE, decode_mesh_glb
from anonymizer.demo.sessions import synthetic_batches, synthetic_session

N = 12


@pytest.fixture(scope="module")
def posed(tmp_path_factory):
    """A session whose joints are the body's own keypoints, written with and without the mesh,
    its GLB, and anny's vertices of every frame."""
    from anonymizer.body.anny_model import PHENOTYPE_LABELS, AnnyBody
    from anonymizer.package.rig import SkeletonRig

    body = AnnyBody(dtype=torch.float64)
    info = synthetic_session(N, fps=25.0)
    rig = SkeletonRig.from_anny(body, info.phenotype, info.pose_bones)
    (batch,) = synthetic_batches(info, batch_size=N)
    pheno = torch.tensor([[info.phenotype[k] for k in PHENOTYPE_LABELS]], dtype=torch.float64)
    with torch.no_grad():
        out = body.pose(pheno, torch.as_tensor(batch.global_orient), torch.as_tensor(batch.transl), torch.as_tensor(batch.body_pose), vertices=True)
    batch = replace(batch, joints3d=out.keypoints.numpy())  # the skeleton is the body's, as the fit's is
    folder = tmp_path_factory.mktemp("scene")
    paths = {"mesh": folder / "mesh.mcap", "plain": folder / "plain.mcap", "glb": folder / "session.glb"}
    for name, with_rig in (("mesh", rig), ("plain", None)):
        with SessionMcapWriter(paths[name], info, rig=with_rig) as writer:
            writer.write(batch)
    with SessionGltfWriter(paths["glb"], info, rig) as writer:
        writer.write(batch)
    return info, batch, out.vertices.numpy(), paths


def test_every_frame_carries_the_mesh_as_an_embedded_glb(posed):
    info, batch, _, paths = posed
    assert verify_session_mcap(paths["mesh"]) == []
    updates = [(raw, m) for raw, m in iter_decoded(paths["mesh"]) if raw.topic == TOPIC_MESH]
    assert {raw.schema_name for raw, _ in updates} == {"foxglove.SceneUpdate"}
    assert [raw.log_time for raw, _ in updates] == [frame_time_ns(f, info.fps) for f in batch.frame.tolist()]
    for _, update in updates:
        (entity,) = update.entities
        assert (entity.frame_id, entity.id) == ("camera", f"{info.subject_id}/mesh")
        (model,) = entity.models
        assert model.media_type == MEDIA_TYPE == "model/gltf-binary" and not model.url and model.data[:4] == b"glTF"
    assert not [raw for raw in iter_decoded(paths["plain"]) if raw[0].topic == TOPIC_MESH]  # no rig, no mesh


def test_the_scene_mesh_is_the_release_mesh_posed_on_the_skeleton(posed):
    info, batch, anny_vertices, paths = posed
    glb = read_glb(paths["glb"])
    primitive = glb.document["meshes"][0]["primitives"][0]
    release_faces = read_accessor(paths["glb"], glb, primitive["indices"]).reshape(-1, 3)
    release_vertices = glb.document["accessors"][primitive["attributes"]["POSITION"]]["count"]
    meshes = [m.entities[0].models[0].data for raw, m in iter_decoded(paths["mesh"]) if raw.topic == TOPIC_MESH]
    skeletons = [m.entities[0].lines[0] for raw, m in iter_decoded(paths["mesh"]) if raw.topic == TOPIC_SCENE]
    assert len(meshes) == len(skeletons) == N
    shown_frames = []
    for i, (data, line) in enumerate(zip(meshes, skeletons)):
        scene_vertices, faces = decode_mesh_glb(data)
        assert len(scene_vertices) == release_vertices == anny_vertices.shape[1] and len(faces) == len(release_faces)
        np.testing.assert_array_equal(faces, release_faces)
        shown = scene_vertices @ FOXGLOVE_GLTF_TURN.T  # what Foxglove's glTF loader does to a scene
        # Where anny puts the body in this frame, to a tenth of a millimetre (16-bit positions).
        np.testing.assert_allclose(shown, anny_vertices[i], atol=1e-4)
        joints = np.array([[p.x, p.y, p.z] for p in line.points])
        np.testing.assert_allclose(joints, batch.joints3d[i], atol=1e-6)
        low, high = shown.min(0), shown.max(0)
        assert ((joints > low - 1e-3) & (joints < high + 1e-3)).all(), f"frame {i}: a joint outside the mesh's box"
        shown_frames.append(shown)
    # It moves: the mesh of the last frame is not the first's.
    assert np.abs(shown_frames[-1] - shown_frames[0]).max() > 0.02


def test_the_mesh_costs_a_bounded_size_per_frame(posed):
    _, _, _, paths = posed
    per_frame = (paths["mesh"].stat().st_size - paths["plain"].stat().st_size) / N
    # 16-bit positions and shared index bytes: about 110 kB a frame for anny; float32 costs 190.
    assert 30_000 < per_frame < 140_000, per_frame


def test_the_release_layout_shows_the_mesh():
    import json

    from anonymizer.package.card import TEMPLATE_DIR

    layout = json.loads((TEMPLATE_DIR / "foxglove-layout.json").read_text())
    topics = layout["configById"]["3D!skeleton"]["topics"]
    assert topics[TOPIC_MESH] == {"visible": True} and topics[TOPIC_SCENE] == {"visible": True}


def test_every_foxglove_message_decodes_with_the_foxglove_sdks_own_schema(posed):
    """Read with the plain ``mcap`` reader and decoded with the schemas Foxglove's SDK ships
    (``foxglove.messages.<Name>.get_schema()``), not the ones the file embeds: the file's are those
    byte for byte, and the mesh, skeleton, camera and 2D keypoints read back through them."""
    import foxglove.messages
    from mcap.reader import make_reader

    from anonymizer.package.mcap_shard import TOPIC_ANNOTATIONS, TOPIC_CAMERA, TOPIC_TF
    from anonymizer.package.messages import message_classes

    info, batch, _, paths = posed
    decoded: dict[str, list] = {}
    with open(paths["mesh"], "rb") as handle:
        for schema, channel, message in make_reader(handle).iter_messages():
            if not schema.name.startswith("foxglove."):
                continue
            official = getattr(foxglove.messages, schema.name.removeprefix("foxglove.")).get_schema()
            assert (schema.encoding, schema.data) == (official.encoding, official.data), schema.name
            decoded.setdefault(channel.topic, []).append(message_classes(official.data)[schema.name].FromString(message.data))
    assert set(decoded) == {TOPIC_MESH, TOPIC_SCENE, TOPIC_CAMERA, TOPIC_ANNOTATIONS, TOPIC_TF}
    assert len(decoded[TOPIC_MESH]) == len(decoded[TOPIC_SCENE]) == len(decoded[TOPIC_CAMERA]) == N
    assert all(m.entities[0].models[0].data[:4] == b"glTF" for m in decoded[TOPIC_MESH])
    names = list(info.keypoint_names)
    indices = list(decoded[TOPIC_SCENE][0].entities[0].lines[0].indices)
    pairs = {(names[a], names[b]) for a, b in zip(indices[0::2], indices[1::2])}
    assert {("nose", "left_eye"), ("left_ear", "left_shoulder"), ("right_ear", "right_shoulder")} <= pairs  # the face joined to the body
    assert decoded[TOPIC_CAMERA][0].width == info.camera.width and decoded[TOPIC_CAMERA][0].K[0] == pytest.approx(info.camera.fx)
    detected = np.flatnonzero(batch.has_keypoints)
    assert len(decoded[TOPIC_ANNOTATIONS]) == len(detected) > 0
    dots = decoded[TOPIC_ANNOTATIONS][0].points[0]
    np.testing.assert_allclose([[p.x, p.y] for p in dots.points], batch.keypoints2d[detected[0], :, :2], atol=1e-3)
    (tf,) = decoded[TOPIC_TF]
    assert {t.child_frame_id for t in tf.transforms} == {"camera"}


def test_a_long_batch_is_posed_a_few_frames_at_a_time_with_the_same_bytes(tmp_path, monkeypatch):
    """The mesh of a 1,024-frame batch is 200 MB of vertices: the writer poses MESH_FRAMES frames
    at a time, so the stage's memory does not grow with the clip, and the file is the same as
    when the whole batch is posed at once."""
    import anonymizer.package.mcap_shard as shard
    from anonymizer.body.anny_model import AnnyBody
    from anonymizer.package.rig import SkeletonRig

    n = 2 * shard.MESH_FRAMES + 5
    info = synthetic_session(n, fps=25.0)
    rig = SkeletonRig.from_anny(AnnyBody(dtype=torch.float64), info.phenotype, info.pose_bones)
    (batch,) = synthetic_batches(info, batch_size=n)
    posed_frames = []
    real = shard.posed_vertices

    def counting(rig_, orient, transl, pose):
        posed_frames.append(len(pose))
        return real(rig_, orient, transl, pose)

    monkeypatch.setattr(shard, "posed_vertices", counting)
    paths = []
    for frames_at_once in (shard.MESH_FRAMES, n):
        monkeypatch.setattr(shard, "MESH_FRAMES", frames_at_once)
        posed_frames.clear()
        paths.append(tmp_path / f"{frames_at_once}.mcap")
        with SessionMcapWriter(paths[-1], info, rig=rig) as writer:
            writer.write(batch)
        assert max(posed_frames) == min(frames_at_once, n) and sum(posed_frames) == n
    assert paths[0].read_bytes() == paths[1].read_bytes()
