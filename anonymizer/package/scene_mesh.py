"""The body mesh of each frame as a small GLB, for Foxglove's 3D panel.

Foxglove draws a ``foxglove.ModelPrimitive`` (glTF binary embedded in ``data``, ``media_type``
``model/gltf-binary``) but does not play a glTF file's skinning animation: it shows the scene as
loaded. The release's skinned, animated GLB would therefore stand still in the 3D panel, so the
MCAP shard embeds, per frame, the mesh posed for that frame: the very vertices and triangles of
the rig the release's GLB and USD carry, skinned here with the rig's own weights.

One frame's GLB holds positions, triangle indices (uint16 when there are fewer than 65,536
vertices, as anny's 13,718 and SMPL's 6,890) and one material; no normals (Foxglove's glTF loader
shades a mesh without normals flat) and nothing else. Positions are 16-bit integers on a grid
spanning the frame's mesh (``KHR_mesh_quantization``, which three.js and so Foxglove read; the
node's scale and translation turn them back into metres): a step of the body's extent / 65,535,
about 0.02 mm for a child, and half the bytes of float32, which zstd barely shrinks (measured on
anny: 147 kB of 165 kB a frame in float32, 79 kB in 16 bits). The indices are the same bytes in
every frame, so the MCAP chunk's zstd stores them about once a chunk.

Axes: the positions are in the entity's frame (the camera frame, metres). Foxglove turns every
glTF scene by +90 degrees about x when it loads it (three.js is Y up, Foxglove Z up, REP-103:
``gltf.scene.rotateX(Math.PI / 2)`` in its ``ModelCache``); the GLB's one node turns by -90
degrees about x first (:data:`FOXGLOVE_GLTF_TURN` undoes it), so the mesh lands on the skeleton.
"""

from __future__ import annotations

import json
import struct

import numpy as np

from anonymizer.package.rig import SkeletonRig

MEDIA_TYPE = "model/gltf-binary"
_GLB_MAGIC, _GLB_VERSION = b"glTF", 2
_CHUNK_JSON, _CHUNK_BIN = 0x4E4F534A, 0x004E4942
_FLOAT, _UNSIGNED_SHORT, _UNSIGNED_INT = 5126, 5123, 5125
_QUANTIZATION = "KHR_mesh_quantization"
_LEVELS = 65535  # uint16 grid steps across the frame's largest extent
_ARRAY_BUFFER, _ELEMENT_ARRAY_BUFFER = 34962, 34963
# What Foxglove's loader applies to a glTF scene: +90 degrees about x (a point p shows at R p).
FOXGLOVE_GLTF_TURN = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])
_UNDO_TURN_QUAT_XYZW = [-float(np.sqrt(0.5)), 0.0, 0.0, float(np.sqrt(0.5))]  # -90 degrees about x
_BASE_COLOUR = [0.80, 0.82, 0.86, 1.0]  # a neutral grey: the skeleton keeps the orange
_SKIN_CHUNK = 16  # frames skinned at once: (16, V, 3, 4) float64 is 26 MB for anny


def _pad4(data: bytes, fill: bytes = b"\0") -> bytes:
    return data + fill * (-len(data) % 4)


def posed_vertices(
    rig: SkeletonRig, global_orient: np.ndarray, transl: np.ndarray, body_pose: np.ndarray
) -> np.ndarray:
    """(T, V, 3) float32 vertices of the rig's mesh posed by (T, 3), (T, 3), (T, NB, 3) parameters.

    Linear blend skinning with every influence the rig holds (anny's nine, SMPL's all) and its
    pose correctives, as :meth:`SkeletonRig.skin`, accumulated one influence at a time so memory
    is (T, V, 3, 4) rather than (T, V, K, 4, 4). Metres, in the frame of the parameters.
    """
    assert rig.has_mesh, "the rig has no mesh"
    out = np.empty((len(body_pose), len(rig.rest_vertices), 3), np.float32)
    for start in range(0, len(body_pose), _SKIN_CHUNK):
        window = slice(start, start + _SKIN_CHUNK)
        local = rig.local_transforms(global_orient[window], transl[window], body_pose[window])
        transforms = rig.skinning_transforms(rig.world_transforms(local))[..., :3, :]  # (t, J, 3, 4)
        blend = np.zeros((len(transforms), len(rig.rest_vertices), 3, 4))
        for k in range(rig.skin_weights.shape[1]):
            blend += rig.skin_weights[None, :, k, None, None] * transforms[:, rig.skin_joints[:, k]]
        rest = np.broadcast_to(rig.rest_vertices, (len(transforms),) + rig.rest_vertices.shape)
        if rig.n_blend_shapes:
            rest = rest + np.einsum("tb,bvd->tvd", rig.blend_weights(body_pose[window]), rig.blend_shapes)
        out[window] = np.einsum("tvij,tvj->tvi", blend[..., :3], rest) + blend[..., 3]
    return out


class MeshGlbEncoder:
    """Encodes one frame's posed vertices of a fixed triangle mesh as GLB bytes.

    The JSON chunk differs between frames only in the positions' bounds, which glTF requires.
    """

    def __init__(self, faces: np.ndarray, n_vertices: int):
        faces = np.asarray(faces)
        if faces.ndim != 2 or faces.shape[1] != 3 or faces.min() < 0 or faces.max() >= n_vertices:
            raise ValueError(f"faces {faces.shape} do not index {n_vertices} vertices")
        small = n_vertices < 1 << 16
        self.n_vertices = n_vertices
        self.n_triangles = len(faces)
        self._indices = _pad4(faces.astype(np.uint16 if small else np.uint32).tobytes())
        self._index_type = _UNSIGNED_SHORT if small else _UNSIGNED_INT

    def encode(self, vertices: np.ndarray) -> bytes:
        """GLB bytes of (V, 3) vertices, metres, in the frame the entity names."""
        vertices = np.asarray(vertices, dtype=np.float64)
        if vertices.shape != (self.n_vertices, 3) or not np.isfinite(vertices).all():
            raise ValueError(f"vertices {vertices.shape}, the mesh has {self.n_vertices} finite ones")
        low = vertices.min(0)
        step = max(float((vertices.max(0) - low).max()) / _LEVELS, 1e-9)
        grid = np.round((vertices - low) / step).astype(np.uint16)  # (V, 3), within 0.._LEVELS
        # glTF aligns each vertex to 4 bytes: three uint16 and a pad (zeros, which zstd drops).
        position_bytes = np.concatenate([grid, np.zeros((len(grid), 1), np.uint16)], axis=1).tobytes()
        document = {
            "asset": {"version": "2.0", "generator": "anonymizer"},
            "extensionsUsed": [_QUANTIZATION],
            "extensionsRequired": [_QUANTIZATION],
            "scene": 0,
            "scenes": [{"nodes": [0]}],
            "nodes": [
                {"rotation": _UNDO_TURN_QUAT_XYZW, "children": [1]},
                {"mesh": 0, "translation": low.tolist(), "scale": [step, step, step]},  # grid -> metres
            ],
            "meshes": [{"primitives": [{"attributes": {"POSITION": 0}, "indices": 1, "material": 0, "mode": 4}]}],
            "materials": [{"pbrMetallicRoughness": {"baseColorFactor": _BASE_COLOUR, "metallicFactor": 0.0, "roughnessFactor": 0.9}}],
            "accessors": [
                {"bufferView": 0, "componentType": _UNSIGNED_SHORT, "count": self.n_vertices, "type": "VEC3",
                 "min": grid.min(0).tolist(), "max": grid.max(0).tolist()},
                {"bufferView": 1, "componentType": self._index_type, "count": 3 * self.n_triangles, "type": "SCALAR"},
            ],
            "bufferViews": [
                {"buffer": 0, "byteOffset": 0, "byteLength": len(position_bytes), "byteStride": 8, "target": _ARRAY_BUFFER},
                {"buffer": 0, "byteOffset": len(position_bytes), "byteLength": 3 * self.n_triangles * (2 if self._index_type == _UNSIGNED_SHORT else 4),
                 "target": _ELEMENT_ARRAY_BUFFER},
            ],
            "buffers": [{"byteLength": len(position_bytes) + len(self._indices)}],
        }
        text = _pad4(json.dumps(document, separators=(",", ":")).encode("utf-8"), b" ")
        binary = position_bytes + self._indices
        total = 12 + 8 + len(text) + 8 + len(binary)
        return b"".join([
            struct.pack("<4sII", _GLB_MAGIC, _GLB_VERSION, total),
            struct.pack("<II", len(text), _CHUNK_JSON), text,
            struct.pack("<II", len(binary), _CHUNK_BIN), binary,
        ])


def _quat_matrix(x: float, y: float, z: float, w: float) -> np.ndarray:
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def decode_mesh_glb(data: bytes) -> tuple[np.ndarray, np.ndarray]:
    """(vertices (V, 3), faces (F, 3) int64) of a GLB from :class:`MeshGlbEncoder`, the vertices
    in the glTF scene's coordinates (every node's transform applied; Foxglove then turns them by
    :data:`FOXGLOVE_GLTF_TURN`). Raises ``ValueError`` on a GLB of another shape."""
    try:
        magic, version, total = struct.unpack_from("<4sII", data, 0)
        if magic != _GLB_MAGIC or version != _GLB_VERSION or total != len(data):
            raise ValueError("not a whole glTF 2 binary")
        length, kind = struct.unpack_from("<II", data, 12)
        if kind != _CHUNK_JSON:
            raise ValueError("the first chunk is not JSON")
        document = json.loads(data[20:20 + length])
        bin_length, kind = struct.unpack_from("<II", data, 20 + length)
        if kind != _CHUNK_BIN:
            raise ValueError("no binary chunk")
        binary = data[28 + length:28 + length + bin_length]

        def accessor(index: int) -> np.ndarray:
            acc = document["accessors"][index]
            view = document["bufferViews"][acc["bufferView"]]
            dtype = np.dtype({_FLOAT: np.float32, _UNSIGNED_SHORT: np.uint16, _UNSIGNED_INT: np.uint32}[acc["componentType"]])
            width = {"VEC3": 3, "SCALAR": 1}[acc["type"]]
            stride = view.get("byteStride", width * dtype.itemsize) // dtype.itemsize
            start = (view.get("byteOffset", 0) + acc.get("byteOffset", 0)) // dtype.itemsize
            flat = np.frombuffer(binary, dtype, (acc["count"] - 1) * stride + width, start * dtype.itemsize)
            return np.lib.stride_tricks.as_strided(flat, (acc["count"], width), (stride * dtype.itemsize, dtype.itemsize)).copy()

        def placed(index: int, parent: np.ndarray) -> tuple[int, np.ndarray] | None:
            node = document["nodes"][index]
            local = np.eye(4)
            local[:3, :3] = _quat_matrix(*node.get("rotation", [0.0, 0.0, 0.0, 1.0])) * np.asarray(node.get("scale", [1.0, 1.0, 1.0]))
            local[:3, 3] = node.get("translation", [0.0, 0.0, 0.0])
            world = parent @ local
            if "mesh" in node:
                return node["mesh"], world
            for child in node.get("children", []):
                found = placed(child, world)
                if found is not None:
                    return found
            return None

        found = placed(document["scenes"][document.get("scene", 0)]["nodes"][0], np.eye(4))
        if found is None:
            raise ValueError("no mesh node")
        mesh, transform = found
        (primitive,) = document["meshes"][mesh]["primitives"]
        local = accessor(primitive["attributes"]["POSITION"]).astype(np.float64)
        faces = accessor(primitive["indices"]).reshape(-1, 3).astype(np.int64)
    except (KeyError, IndexError, TypeError, struct.error) as exc:
        raise ValueError(f"not a mesh GLB of this package ({type(exc).__name__}: {exc})") from None
    return local @ transform[:3, :3].T + transform[:3, 3], faces
