"""Independent readers for the format tests, sharing no code with :mod:`anonymizer.package`:
BVH joint positions by the BVH rules alone, glTF vertices morphed and skinned with pygltflib's
parse alone."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation


def bvh_joint_positions(data, row: np.ndarray) -> np.ndarray:
    """Joint positions of one BVH frame, by the BVH rules alone."""
    positions = np.zeros((len(data.names), 3))
    rotations = [np.eye(3)] * len(data.names)
    column = 0
    for j, channels in enumerate(data.channels):
        values = row[column:column + len(channels)]
        column += len(channels)
        rotation, offset = np.eye(3), data.offsets[j].copy()
        for name, value in zip(channels, values):
            if name.endswith("position"):
                offset["XYZ".index(name[0])] = value
            else:
                rotation = rotation @ Rotation.from_euler(name[0].lower(), value, degrees=True).as_matrix()
        parent = data.parents[j]
        if parent < 0:
            rotations[j], positions[j] = rotation, offset
        else:
            rotations[j] = rotations[parent] @ rotation
            positions[j] = positions[parent] + rotations[parent] @ data.offsets[j]
    return positions


def gltf_accessor(gltf, index: int) -> np.ndarray:
    """(count, width) values of accessor ``index`` of a loaded GLB."""
    acc = gltf.accessors[index]
    view = gltf.bufferViews[acc.bufferView]
    dtype = {5126: np.float32, 5123: np.uint16, 5125: np.uint32}[acc.componentType]
    width = {"SCALAR": 1, "VEC3": 3, "VEC4": 4, "MAT4": 16}[acc.type]
    offset = (view.byteOffset or 0) + (acc.byteOffset or 0)
    return np.frombuffer(gltf.binary_blob(), dtype, acc.count * width, offset).reshape(acc.count, width)


def gltf_skinned_points(path, index: int) -> np.ndarray:
    """(V, 3) vertices of frame ``index``: morph targets then skin, read with pygltflib alone."""
    import pygltflib

    gltf = pygltflib.GLTF2().load(str(path))

    def accessor(i):
        return gltf_accessor(gltf, i)

    trs = {i: [np.array(n.translation or [0.0] * 3), np.array(n.rotation or [0.0, 0.0, 0.0, 1.0])] for i, n in enumerate(gltf.nodes)}
    animation = gltf.animations[0]
    morph = None
    for channel in animation.channels:
        values = accessor(animation.samplers[channel.sampler].output)
        if channel.target.path == "weights":
            n_targets = len(gltf.meshes[0].weights)
            morph = values[:, 0].reshape(-1, n_targets)[index].astype(np.float64)
        else:
            trs[channel.target.node][0 if channel.target.path == "translation" else 1] = values[index]
    parents = {c: i for i, n in enumerate(gltf.nodes) for c in (n.children or [])}

    def world(i):
        local = np.eye(4)
        local[:3, :3] = Rotation.from_quat(trs[i][1]).as_matrix()
        local[:3, 3] = trs[i][0]
        return local if i not in parents else world(parents[i]) @ local

    skin = gltf.skins[0]
    inverse_bind = accessor(skin.inverseBindMatrices).reshape(-1, 4, 4).transpose(0, 2, 1)
    joints = np.array([world(j) @ inverse_bind[k] for k, j in enumerate(skin.joints)])
    primitive = gltf.meshes[0].primitives[0]
    rest = accessor(primitive.attributes.POSITION).astype(np.float64)
    if morph is not None:
        rest = rest + sum(w * accessor(t["POSITION"] if isinstance(t, dict) else t.POSITION) for w, t in zip(morph, primitive.targets))
    skinned = np.zeros_like(rest)
    s = 0
    while getattr(primitive.attributes, f"JOINTS_{s}", None) is not None:
        ids = accessor(getattr(primitive.attributes, f"JOINTS_{s}")).astype(int)
        weights = accessor(getattr(primitive.attributes, f"WEIGHTS_{s}")).astype(np.float64)
        for c in range(4):
            m = joints[ids[:, c]]
            skinned += weights[:, c:c + 1] * (np.einsum("vij,vj->vi", m[:, :3, :3], rest) + m[:, :3, 3])
        s += 1
    return skinned
