"""glTF 2.0 binary (GLB) export of a session: the skinned body mesh and its animation.

Scene: a node ``Subject`` (rotation 180 degrees about x, turning the fit's OpenCV camera frame
Y up, glTF's convention) holds the joint hierarchy (every body-model bone, at its reference
pose) and the mesh node. The mesh is stored once in the bind pose with positions, normals,
triangle indices and every skin influence of the body model: anny has up to nine per vertex,
stored as ``JOINTS_0..2``/``WEIGHTS_0..2`` sorted by weight, so a viewer that reads only the
first set still gets the four largest. One animation ``motion`` samples, per frame (times in
seconds from the clip start, linear interpolation), the root's translation and rotation and the
posed bones' rotations. Units are metres.

The file streams: per-joint animation data goes to temporary files next to the output while
frames arrive, and the GLB is assembled from them on close, so memory holds one batch. Nothing
but geometry and animation is written (no names of people, no dates; ``asset.generator`` only).
The ``Subject`` node's ``extras`` hold ``bodyModel``, ``bodyShape`` (the shape parameters by
name) and ``meshOmitted``.

**SMPL-A** (:meth:`~anonymizer.package.rig.SkeletonRig.from_smpl`): its pose correctives are
morph targets of the mesh (glTF applies morph targets before skinning, as SMPL applies its
correctives), their weights sampled per frame by a ``weights`` channel. All 207 targets are
exact and cost about 17 MB a file (6,890 vertices); fewer (``pose_corrective_components``) keep
the leading principal directions of SMPL's ``posedirs``. SMPL's licence forbids redistributing
the model, so by default (``embed_licensed_mesh`` false) an SMPL-A GLB holds no mesh, skin or
morph target: the joint hierarchy and its animation only, like the BVH.
"""

from __future__ import annotations

import json
import shutil
import struct
from dataclasses import dataclass
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np

from anonymizer.core.errors import StageError
from anonymizer.package.ledger import FileLedger, HashingFile, SealedOutput
from anonymizer.package.rig import SkeletonRig, matrix_to_quat_xyzw
from anonymizer.package.session import FrameBatch, FrameSequence, SessionInfo

GLB_MAGIC = b"glTF"
GLB_VERSION = 2
_CHUNK_JSON = 0x4E4F534A
_CHUNK_BIN = 0x004E4942
_FLOAT, _UNSIGNED_SHORT, _UNSIGNED_INT = 5126, 5123, 5125
_ARRAY_BUFFER, _ELEMENT_ARRAY_BUFFER = 34962, 34963
_COMPONENTS = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT4": 16}
_COMPONENT_BYTES = {5120: 1, 5121: 1, 5122: 2, 5123: 2, 5125: 4, 5126: 4}
_INFLUENCES_PER_SET = 4
_CV_TO_Y_UP_QUAT = [1.0, 0.0, 0.0, 0.0]  # 180 degrees about x, (x, y, z, w)
GENERATOR = "anonymizer"


def _pad4(n: int) -> int:
    return (n + 3) & ~3


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(V, 3) unit area-weighted vertex normals of a triangle mesh."""
    corners = vertices[faces]  # (F, 3, 3)
    face_normals = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
    normals = np.zeros_like(vertices)
    for k in range(3):
        np.add.at(normals, faces[:, k], face_normals)
    length = np.linalg.norm(normals, axis=1, keepdims=True)
    return normals / np.where(length > 0, length, 1.0)


@dataclass
class _Blob:
    """Static binary data laid out as buffer views, 4-byte aligned."""

    parts: list[bytes]
    views: list[dict[str, Any]]
    size: int = 0

    def add(self, data: bytes, target: int | None = None) -> int:
        view: dict[str, Any] = {"buffer": 0, "byteOffset": self.size, "byteLength": len(data)}
        if target is not None:
            view["target"] = target
        self.views.append(view)
        padded = _pad4(len(data))
        self.parts.append(data + b"\0" * (padded - len(data)))
        self.size += padded
        return len(self.views) - 1


class SessionGltfWriter(SealedOutput):
    """Context manager writing one session's GLB; ``write`` takes frame batches."""

    def __init__(self, path: str | Path, info: SessionInfo, rig: SkeletonRig, ledger: FileLedger | None = None):
        super().__init__(path, ledger)
        if len(rig.animated) != len(info.pose_bones) + 1:
            raise StageError("package", info.session_id, "the rig does not pose the session's bones")
        self.info = info
        self.rig = rig
        self._sequence = FrameSequence(info)
        self._parts_dir = self.path.with_name(self.path.name + ".parts")
        self._streams: dict[str, BinaryIO] = {}

    def _open(self) -> None:
        if self._parts_dir.exists():
            shutil.rmtree(self._parts_dir)
        self._parts_dir.mkdir(parents=True)
        names = ["times", "root_translation"] + [f"rotation_{a}" for a in range(len(self.rig.animated))]
        if self.rig.n_blend_shapes:
            names.append("blend_weights")
        self._streams = {name: open(self._parts_dir / name, "wb") for name in names}

    def write(self, batch: FrameBatch) -> None:
        self._sequence.admit(batch)
        local = self.rig.local_transforms(batch.global_orient, batch.transl, batch.body_pose)  # (T, A, 4, 4)
        quats = matrix_to_quat_xyzw(local[..., :3, :3]).astype(np.float32)  # (T, A, 4)
        self._streams["times"].write((batch.frame / self.info.fps).astype(np.float32).tobytes())
        self._streams["root_translation"].write(local[:, 0, :3, 3].astype(np.float32).tobytes())
        for a in range(quats.shape[1]):
            self._streams[f"rotation_{a}"].write(np.ascontiguousarray(quats[:, a]).tobytes())
        if self.rig.n_blend_shapes:
            self._streams["blend_weights"].write(self.rig.blend_weights(batch.body_pose).astype(np.float32).tobytes())

    def _close_streams(self) -> None:
        for stream in self._streams.values():
            stream.close()
        self._streams = {}

    def _finish(self) -> tuple[int, str]:
        self._sequence.require_complete()
        self._close_streams()
        try:
            document, blob, stream_views = self._document()
            text = json.dumps(document, separators=(",", ":"), sort_keys=True).encode("utf-8")
            text += b" " * (_pad4(len(text)) - len(text))
            bin_length = blob.size + sum(_pad4(length) for _, length in stream_views)
            total = 12 + 8 + len(text) + 8 + bin_length
            out = HashingFile(self.tmp)
            try:
                out.write(struct.pack("<4sII", GLB_MAGIC, GLB_VERSION, total))
                out.write(struct.pack("<II", len(text), _CHUNK_JSON) + text)
                out.write(struct.pack("<II", bin_length, _CHUNK_BIN))
                for part in blob.parts:
                    out.write(part)
                for name, length in stream_views:
                    with open(self._parts_dir / name, "rb") as source:
                        while chunk := source.read(1 << 20):
                            out.write(chunk)
                    out.write(b"\0" * (_pad4(length) - length))
            finally:
                out.close()
            if out.size != total:
                raise StageError("package", self.info.session_id, f"GLB is {out.size} bytes, header says {total}")
            return out.size, out.sha256
        finally:
            shutil.rmtree(self._parts_dir, ignore_errors=True)

    def _abort(self) -> None:
        self._close_streams()
        shutil.rmtree(self._parts_dir, ignore_errors=True)

    def _document(self) -> tuple[dict[str, Any], _Blob, list[tuple[str, int]]]:
        rig, info = self.rig, self.info
        n_frames, n_joints = info.n_frames, rig.n_joints
        blob = _Blob([], [])
        accessors: list[dict[str, Any]] = []

        def accessor(view: int, component: int, kind: str, count: int, **extra: Any) -> int:
            accessors.append({"bufferView": view, "componentType": component, "type": kind, "count": count, **extra})
            return len(accessors) - 1

        # Joints are nodes 0..J-1 (the body model's order); then the mesh node, then Subject.
        primitive: dict[str, Any] | None = None
        ibm = -1
        if rig.has_mesh:
            inverse_bind = np.linalg.inv(rig.bind_world)  # (J, 4, 4), column-vector convention
            ibm = accessor(
                blob.add(np.ascontiguousarray(np.swapaxes(inverse_bind, -1, -2), np.float32).tobytes()),
                _FLOAT, "MAT4", n_joints,
            )
            primitive = self._primitive(blob, accessor)

        # Streamed animation data follows the static blob, in this order.
        stream_views: list[tuple[str, int]] = [("times", 4 * n_frames), ("root_translation", 12 * n_frames)]
        stream_views += [(f"rotation_{a}", 16 * n_frames) for a in range(len(rig.animated))]
        if rig.n_blend_shapes:
            stream_views.append(("blend_weights", 4 * rig.n_blend_shapes * n_frames))
        offset = blob.size
        views = list(blob.views)
        stream_accessors: dict[str, int] = {}
        first, last = info.first_frame / info.fps, (info.first_frame + n_frames - 1) / info.fps
        for name, length in stream_views:
            views.append({"buffer": 0, "byteOffset": offset, "byteLength": length})
            offset += _pad4(length)
            if name == "times":
                stream_accessors[name] = accessor(len(views) - 1, _FLOAT, "SCALAR", n_frames, min=[first], max=[last])
            elif name == "blend_weights":
                stream_accessors[name] = accessor(len(views) - 1, _FLOAT, "SCALAR", n_frames * rig.n_blend_shapes)
            else:
                stream_accessors[name] = accessor(len(views) - 1, _FLOAT, "VEC3" if name == "root_translation" else "VEC4", n_frames)

        nodes: list[dict[str, Any]] = []
        for j in range(n_joints):
            local = rig.reference_local[j]
            node: dict[str, Any] = {
                "name": rig.joint_names[j],
                "translation": local[:3, 3].tolist(),
                "rotation": matrix_to_quat_xyzw(local[:3, :3]).tolist(),
            }
            children = np.flatnonzero(rig.parents == j).tolist()
            if children:
                node["children"] = children
            nodes.append(node)
        extras = {
            "bodyModel": rig.body_model,
            "bodyShape": {k: float(v) for k, v in info.phenotype.items()},
            "meshOmitted": not rig.has_mesh,
        }
        mesh_node = n_joints
        if primitive is not None:
            nodes.append({"name": "Body", "mesh": 0, "skin": 0})
        subject = len(nodes)
        nodes.append({
            "name": "Subject", "rotation": _CV_TO_Y_UP_QUAT, "extras": extras,
            "children": [0, mesh_node] if primitive is not None else [0],
        })

        samplers = [{"input": stream_accessors["times"], "output": stream_accessors["root_translation"], "interpolation": "LINEAR"}]
        channels = [{"sampler": 0, "target": {"node": int(rig.animated[0]), "path": "translation"}}]
        for a, joint in enumerate(rig.animated.tolist()):
            samplers.append({"input": stream_accessors["times"], "output": stream_accessors[f"rotation_{a}"], "interpolation": "LINEAR"})
            channels.append({"sampler": len(samplers) - 1, "target": {"node": joint, "path": "rotation"}})
        if primitive is not None and rig.n_blend_shapes:
            samplers.append({"input": stream_accessors["times"], "output": stream_accessors["blend_weights"], "interpolation": "LINEAR"})
            channels.append({"sampler": len(samplers) - 1, "target": {"node": mesh_node, "path": "weights"}})

        document: dict[str, Any] = {
            "asset": {"version": "2.0", "generator": GENERATOR},
            "scene": 0,
            "scenes": [{"nodes": [subject]}],
            "nodes": nodes,
            "animations": [{"name": "motion", "samplers": samplers, "channels": channels}],
            "accessors": accessors,
            "bufferViews": views,
            "buffers": [{"byteLength": offset}],
        }
        if primitive is not None:
            mesh: dict[str, Any] = {"name": "Body", "primitives": [primitive]}
            if rig.n_blend_shapes:
                mesh["weights"] = [0.0] * rig.n_blend_shapes
            document["meshes"] = [mesh]
            document["skins"] = [{"joints": list(range(n_joints)), "inverseBindMatrices": ibm, "skeleton": 0}]
        return document, blob, stream_views

    def _primitive(self, blob: _Blob, accessor) -> dict[str, Any]:
        """The mesh primitive: bind-pose positions, normals, every skin influence, morph targets."""
        rig = self.rig
        assert rig.rest_vertices is not None and rig.faces is not None
        assert rig.skin_weights is not None and rig.skin_joints is not None
        positions = rig.rest_vertices.astype(np.float32)
        attributes = {
            "POSITION": accessor(
                blob.add(positions.tobytes(), _ARRAY_BUFFER), _FLOAT, "VEC3", len(positions),
                min=positions.min(0).tolist(), max=positions.max(0).tolist(),
            ),
            "NORMAL": accessor(
                blob.add(vertex_normals(rig.rest_vertices, rig.faces).astype(np.float32).tobytes(), _ARRAY_BUFFER),
                _FLOAT, "VEC3", len(positions),
            ),
        }
        order = np.argsort(-rig.skin_weights, axis=1, kind="stable")
        weights = np.take_along_axis(rig.skin_weights, order, axis=1)
        joints = np.take_along_axis(rig.skin_joints, order, axis=1)
        n_sets = -(-weights.shape[1] // _INFLUENCES_PER_SET)
        width = n_sets * _INFLUENCES_PER_SET
        weights = np.pad(weights, ((0, 0), (0, width - weights.shape[1])))
        joints = np.pad(joints, ((0, 0), (0, width - joints.shape[1])))
        joints = np.where(weights > 0, joints, 0)
        for s in range(n_sets):
            columns = slice(s * _INFLUENCES_PER_SET, (s + 1) * _INFLUENCES_PER_SET)
            attributes[f"JOINTS_{s}"] = accessor(
                blob.add(np.ascontiguousarray(joints[:, columns], np.uint16).tobytes(), _ARRAY_BUFFER),
                _UNSIGNED_SHORT, "VEC4", len(positions),
            )
            attributes[f"WEIGHTS_{s}"] = accessor(
                blob.add(np.ascontiguousarray(weights[:, columns], np.float32).tobytes(), _ARRAY_BUFFER),
                _FLOAT, "VEC4", len(positions),
            )
        index_type = _UNSIGNED_SHORT if len(positions) <= 0xFFFF else _UNSIGNED_INT
        indices = rig.faces.astype(np.uint16 if index_type == _UNSIGNED_SHORT else np.uint32).reshape(-1)
        primitive: dict[str, Any] = {
            "attributes": attributes,
            "indices": accessor(blob.add(indices.tobytes(), _ELEMENT_ARRAY_BUFFER), index_type, "SCALAR", len(indices)),
            "mode": 4,
        }
        if rig.n_blend_shapes:
            assert rig.blend_shapes is not None
            targets = []
            for offsets in rig.blend_shapes.astype(np.float32):
                targets.append({"POSITION": accessor(
                    blob.add(offsets.tobytes(), _ARRAY_BUFFER), _FLOAT, "VEC3", len(offsets),
                    min=offsets.min(0).tolist(), max=offsets.max(0).tolist(),
                )})
            primitive["targets"] = targets
        return primitive


@dataclass(frozen=True)
class Glb:
    """A parsed GLB: its JSON document and the binary chunk's place in the file."""

    document: dict[str, Any]
    bin_offset: int
    bin_length: int


class GlbError(ValueError):
    """A GLB file is malformed."""


def read_glb(path: str | Path) -> Glb:
    """Parse the GLB container and JSON; raise :class:`GlbError` on any structural fault."""
    path = Path(path)
    size = path.stat().st_size
    with open(path, "rb") as handle:
        header = handle.read(12)
        if len(header) != 12:
            raise GlbError("shorter than a GLB header")
        magic, version, total = struct.unpack("<4sII", header)
        if magic != GLB_MAGIC or version != GLB_VERSION:
            raise GlbError(f"not a glTF 2 binary (magic {magic!r}, version {version})")
        if total != size:
            raise GlbError(f"header says {total} bytes, file has {size}")
        length, kind = struct.unpack("<II", handle.read(8))
        if kind != _CHUNK_JSON or 20 + length > size:
            raise GlbError("the first chunk is not a JSON chunk inside the file")
        try:
            document = json.loads(handle.read(length))
        except ValueError as exc:
            raise GlbError(f"JSON chunk does not parse ({exc})") from None
        bin_offset = 20 + length + 8
        chunk = handle.read(8)
        if len(chunk) != 8:
            raise GlbError("no binary chunk")
        bin_length, kind = struct.unpack("<II", chunk)
        if kind != _CHUNK_BIN or bin_offset + bin_length != size:
            raise GlbError("the binary chunk does not end the file")
    if not isinstance(document, dict):
        raise GlbError("the JSON chunk is not an object")
    return Glb(document, bin_offset, bin_length)


def read_accessor(path: str | Path, glb: Glb, index: int) -> np.ndarray:
    """(count, components) values of one accessor (tightly packed views only)."""
    acc = glb.document["accessors"][index]
    view = glb.document["bufferViews"][acc["bufferView"]]
    dtype = {5126: np.float32, 5123: np.uint16, 5125: np.uint32, 5121: np.uint8}[acc["componentType"]]
    components = _COMPONENTS[acc["type"]]
    start = glb.bin_offset + view.get("byteOffset", 0) + acc.get("byteOffset", 0)
    count = acc["count"] * components
    with open(path, "rb") as handle:
        handle.seek(start)
        values = np.frombuffer(handle.read(count * np.dtype(dtype).itemsize), dtype=dtype)
    if len(values) != count:
        raise GlbError(f"accessor {index} runs past the end of the file")
    return values.reshape(acc["count"], components)


def verify_glb(path: str | Path, expected_frames: int | None = None) -> list[str]:
    """Problems with a GLB: container, references and bounds, and the animation's values."""
    path = Path(path)
    try:
        glb = read_glb(path)
    except (GlbError, OSError, struct.error) as exc:
        return [f"{path}: invalid GLB ({exc})"]
    doc = glb.document
    problems = []
    try:
        if doc["asset"]["version"] != "2.0":
            problems.append(f"{path}: asset version {doc['asset']['version']}")
        if doc["buffers"][0]["byteLength"] > glb.bin_length:
            problems.append(f"{path}: buffer 0 is longer than the binary chunk")
        views = doc["bufferViews"]
        for i, view in enumerate(views):
            if view.get("byteOffset", 0) + view["byteLength"] > glb.bin_length:
                problems.append(f"{path}: bufferView {i} runs past the binary chunk")
        for i, acc in enumerate(doc["accessors"]):
            view = views[acc["bufferView"]]
            need = acc["count"] * _COMPONENTS[acc["type"]] * _COMPONENT_BYTES[acc["componentType"]]
            if acc.get("byteOffset", 0) + need > view["byteLength"]:
                problems.append(f"{path}: accessor {i} runs past its bufferView")
        n_nodes = len(doc["nodes"])
        for i, node in enumerate(doc["nodes"]):
            if any(not 0 <= c < n_nodes for c in node.get("children", [])):
                problems.append(f"{path}: node {i} has a child outside the nodes")
        if problems:
            return problems
        if doc.get("meshes"):
            problems.extend(_mesh_problems(path, glb))
        animation = doc["animations"][0]
        times = read_accessor(path, glb, animation["samplers"][0]["input"])[:, 0]
        if expected_frames is not None and len(times) != expected_frames:
            problems.append(f"{path}: {len(times)} animation frames, the session has {expected_frames}")
        if len(times) > 1 and not np.all(np.diff(times) > 0):
            problems.append(f"{path}: animation times do not increase")
        for s, sampler in enumerate(animation["samplers"]):
            values = read_accessor(path, glb, sampler["output"])
            if not np.isfinite(values).all():
                problems.append(f"{path}: sampler {s} holds non-finite values")
            elif values.shape[1] == 4 and np.abs(np.linalg.norm(values, axis=1) - 1).max() > 1e-3:
                problems.append(f"{path}: sampler {s} holds rotations that are not unit quaternions")
    except (KeyError, IndexError, TypeError, GlbError) as exc:
        problems.append(f"{path}: malformed glTF document ({type(exc).__name__}: {exc})")
    return problems


def _mesh_problems(path: Path, glb: Glb) -> list[str]:
    """Problems with the mesh primitive: indices, skin influences and morph targets."""
    doc = glb.document
    problems = []
    primitive = doc["meshes"][0]["primitives"][0]
    n_vertices = doc["accessors"][primitive["attributes"]["POSITION"]]["count"]
    if int(read_accessor(path, glb, primitive["indices"]).max()) >= n_vertices:
        problems.append(f"{path}: a triangle index is outside the vertices")
    for name, index in primitive["attributes"].items():
        values = read_accessor(path, glb, index)
        if name.startswith("JOINTS") and int(values.max()) >= len(doc["skins"][0]["joints"]):
            problems.append(f"{path}: {name} names a joint outside the skin")
        if values.dtype.kind == "f" and not np.isfinite(values).all():
            problems.append(f"{path}: non-finite {name}")
    weight_sum = sum(read_accessor(path, glb, i).sum(1) for n, i in primitive["attributes"].items() if n.startswith("WEIGHTS"))
    if np.abs(weight_sum - 1).max() > 1e-3:
        problems.append(f"{path}: skin weights do not sum to 1")
    targets = primitive.get("targets", [])
    if len(targets) != len(doc["meshes"][0].get("weights", [])):
        problems.append(f"{path}: {len(targets)} morph targets, {len(doc['meshes'][0].get('weights', []))} default weights")
    for t, target in enumerate(targets):
        if doc["accessors"][target["POSITION"]]["count"] != n_vertices:
            problems.append(f"{path}: morph target {t} does not cover the vertices")
    return problems
