"""What a release's files carry: the protobuf messages of MCAP shards and the JSON documents.

**MCAP messages** (protobuf, package ``anonymizer``, schema version :data:`SHARD_SCHEMA_VERSION`).
The descriptors are built here in code, so no ``protoc`` is needed, and each MCAP file embeds
them as a ``FileDescriptorSet`` (schema encoding ``protobuf``), which Foxglove and
``mcap-protobuf-support`` decode without this code. Per-frame arrays are float32 and flattened
row-major, with their shapes given by the ``Subject`` message:

- ``anonymizer.Subject`` (once, at time 0): who and what the session is: pseudonyms, body model,
  phenotype, the names of the posed bones and keypoints, frame rate and frame range.
- ``anonymizer.BodyParams`` (per frame): ``global_orient`` (3, axis-angle, radians, camera frame),
  ``transl`` (3, metres, camera frame), ``body_pose`` (len(pose_bones) x 3, axis-angle, radians),
  ``reprojection_error_px``, ``observed`` (False where the frame was interpolated).
- ``anonymizer.Joints3D`` (per frame): ``positions`` (len(keypoint_names) x 3, metres, camera frame),
  ``observed`` (len(keypoint_names): True where the fit used a detection of the keypoint; False
  out of view, rejected as a detector error or interpolated, where the priors placed it).
- ``anonymizer.Keypoints2D`` (per frame the subject was detected): ``keypoints``
  (len(keypoint_names) x 3: x px, y px, confidence 0-1).

A change to any message must come with a new :data:`SHARD_SCHEMA_VERSION`; the golden
descriptor in ``tests/golden/`` fails a test otherwise.

**JSON documents** (pydantic models with JSON Schemas, ``"$schema"`` naming their ``$id``):
``subjects/<pseudonym>/subject.json`` is a :class:`SubjectDocument`. :data:`MESSAGE_MODELS` lists
the models whose JSON Schemas ``anonymizer schemas`` publishes in ``schemas/``.

Coordinates are those of the fit: metres, OpenCV camera frame (x right, y down, z forward).
A session whose camera and floor were calibrated also states its gravity-aligned ``world``
frame (:mod:`anonymizer.package.world`): the session document's ``world`` and the MCAP ``/tf``
carry the world-from-camera transform, the frame table and ``.npz`` the trajectories in it.
Times are from the start of the clip, never wall-clock times.
"""

from __future__ import annotations

import functools
from typing import TYPE_CHECKING, Any, ClassVar, Literal, TypeVar

from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from pydantic import BaseModel, ConfigDict, Field

from anonymizer.package.world import CAMERA, GRAVITY_WORLD, NO_WORLD_REASON, WORLD, WORLD_FRAME_TEXT

if TYPE_CHECKING:
    from anonymizer.package.world import WorldFrame

SCHEMA_ID_PREFIX = "https://anonymizer.invalid/schemas/"
JSON_SCHEMA_DIALECT = "https://json-schema.org/draft/2020-12/schema"

SHARD_PROTO_FILE = "anonymizer/shard.proto"
SHARD_PROTO_PACKAGE = "anonymizer"
SHARD_SCHEMA_VERSION = "2.3.0"  # 2.1.0: Joints3D.observed; 2.2.0: /keypoints/annotations, the face joined to the shoulders; 2.3.0: /scene/mesh, the world frame in /tf

SUBJECT = "anonymizer.Subject"
BODY_PARAMS = "anonymizer.BodyParams"
JOINTS_3D = "anonymizer.Joints3D"
KEYPOINTS_2D = "anonymizer.Keypoints2D"

_F = descriptor_pb2.FieldDescriptorProto
_SCALAR = _F.LABEL_OPTIONAL
_REPEATED = _F.LABEL_REPEATED
_OPTIONAL = "optional"  # proto3 ``optional``: presence is recorded

# message -> fields (name, number, type, label). Field numbers are never reused.
_MESSAGES: dict[str, list[tuple[str, int, int, Any]]] = {
    "Subject": [
        ("subject_id", 1, _F.TYPE_STRING, _SCALAR),
        ("session_id", 2, _F.TYPE_STRING, _SCALAR),
        ("body_model", 3, _F.TYPE_STRING, _SCALAR),
        ("phenotype_labels", 4, _F.TYPE_STRING, _REPEATED),
        ("phenotype", 5, _F.TYPE_DOUBLE, _REPEATED),
        ("pose_bones", 6, _F.TYPE_STRING, _REPEATED),
        ("keypoint_names", 7, _F.TYPE_STRING, _REPEATED),
        ("fps", 8, _F.TYPE_DOUBLE, _SCALAR),
        ("first_frame", 9, _F.TYPE_UINT32, _SCALAR),
        ("n_frames", 10, _F.TYPE_UINT32, _SCALAR),
        ("age_years", 11, _F.TYPE_DOUBLE, _OPTIONAL),
        ("height_m", 12, _F.TYPE_DOUBLE, _SCALAR),
        ("image_width", 13, _F.TYPE_UINT32, _SCALAR),
        ("image_height", 14, _F.TYPE_UINT32, _SCALAR),
    ],
    "BodyParams": [
        ("frame", 1, _F.TYPE_UINT32, _SCALAR),
        ("global_orient", 2, _F.TYPE_FLOAT, _REPEATED),
        ("transl", 3, _F.TYPE_FLOAT, _REPEATED),
        ("body_pose", 4, _F.TYPE_FLOAT, _REPEATED),
        ("reprojection_error_px", 5, _F.TYPE_FLOAT, _SCALAR),
        ("observed", 6, _F.TYPE_BOOL, _SCALAR),
    ],
    "Joints3D": [
        ("frame", 1, _F.TYPE_UINT32, _SCALAR),
        ("positions", 2, _F.TYPE_FLOAT, _REPEATED),
        ("observed", 3, _F.TYPE_BOOL, _REPEATED),
    ],
    "Keypoints2D": [
        ("frame", 1, _F.TYPE_UINT32, _SCALAR),
        ("keypoints", 2, _F.TYPE_FLOAT, _REPEATED),
    ],
}


def shard_file_descriptor() -> descriptor_pb2.FileDescriptorProto:
    """The ``anonymizer/shard.proto`` file descriptor (proto3) of the shard messages."""
    file = descriptor_pb2.FileDescriptorProto(
        name=SHARD_PROTO_FILE, package=SHARD_PROTO_PACKAGE, syntax="proto3"
    )
    for message_name, fields in _MESSAGES.items():
        message = file.message_type.add(name=message_name)
        for name, number, kind, label in fields:
            field = message.field.add(name=name, number=number, type=kind, json_name=_camel(name))
            if label == _OPTIONAL:
                # proto3 optional = a synthetic one-field oneof, declared after the real ones.
                field.label = _F.LABEL_OPTIONAL
                field.proto3_optional = True
                field.oneof_index = len(message.oneof_decl)
                message.oneof_decl.add(name=f"_{name}")
            else:
                field.label = label
    return file


def _camel(name: str) -> str:
    head, *rest = name.split("_")
    return head + "".join(part.capitalize() for part in rest)


@functools.cache
def shard_descriptor_set() -> bytes:
    """The serialized ``FileDescriptorSet`` embedded as every shard message's MCAP schema."""
    return descriptor_pb2.FileDescriptorSet(file=[shard_file_descriptor()]).SerializeToString(
        deterministic=True
    )


def message_classes(descriptor_set: bytes) -> dict[str, type]:
    """Full message name -> generated class, for every message of a serialized descriptor set.

    A fresh pool per set, so a file's embedded schema is decoded as written, never as this
    code's copy of it. Raises ``TypeError``/``google.protobuf.message.DecodeError`` on a
    malformed set.
    """
    files = descriptor_pb2.FileDescriptorSet.FromString(descriptor_set)
    pool = descriptor_pool.DescriptorPool()
    for file in files.file:
        pool.Add(file)
    classes: dict[str, type] = {}
    for file in files.file:
        described = pool.FindFileByName(file.name)
        for descriptor in described.message_types_by_name.values():
            _collect(descriptor, classes)
    return classes


def _collect(descriptor, classes: dict[str, type]) -> None:
    classes[descriptor.full_name] = message_factory.GetMessageClass(descriptor)
    for nested in descriptor.nested_types:
        _collect(nested, classes)


@functools.cache
def shard_classes() -> dict[str, type]:
    """This code's classes of the shard messages, by full name."""
    return message_classes(shard_descriptor_set())


# --- JSON documents ---------------------------------------------------------------------------


class _Document(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

    SCHEMA_NAME: ClassVar[str]
    SCHEMA_VERSION: ClassVar[str]


class CameraDocument(_Document):
    """Pinhole camera at the origin, OpenCV axes (x right, y down, z forward)."""

    SCHEMA_NAME: ClassVar[str] = "anonymizer.Camera"
    SCHEMA_VERSION: ClassVar[str] = "1.0.0"

    fx: float = Field(gt=0, description="focal length, pixels")
    fy: float = Field(gt=0, description="focal length, pixels")
    cx: float = Field(description="principal point, pixels")
    cy: float = Field(description="principal point, pixels")
    width: int = Field(gt=0, description="image width, pixels")
    height: int = Field(gt=0, description="image height, pixels")


class WorldDocument(_Document):
    """A session's gravity-aligned world frame (:mod:`anonymizer.package.world`)."""

    SCHEMA_NAME: ClassVar[str] = "anonymizer.World"
    SCHEMA_VERSION: ClassVar[str] = "1.0.0"

    world_from_camera: list[list[float]] = Field(
        min_length=4, max_length=4, description="4 x 4 rigid transform: x_world = M @ (x_camera, 1), metres"
    )
    up_axis: Literal["z"] = Field("z", description="the world axis against gravity; the floor is z = 0")
    gravity: tuple[float, float, float] = Field(GRAVITY_WORLD, description="unit direction of gravity, world frame")
    description: str = Field(WORLD_FRAME_TEXT, description="the frame's convention, in words")


class SessionDocument(_Document):
    """One session (clip) of one subject: what its files hold and how to read them."""

    SCHEMA_NAME: ClassVar[str] = "anonymizer.Session"
    SCHEMA_VERSION: ClassVar[str] = "1.1.0"  # 1.1.0: coordinate_frames, world, world_absent

    session_id: str = Field(description="pseudonymous session (clip) id")
    fps: float = Field(gt=0, description="frames per second")
    first_frame: int = Field(ge=0, description="first clip frame of this subject")
    n_frames: int = Field(gt=0, description="consecutive frames from first_frame")
    observed_frames: int = Field(ge=0, description="frames fitted to a detection, not interpolated")
    keypoint_frames: int = Field(ge=0, description="frames with 2D keypoints")
    phenotype: dict[str, float] = Field(description="body-model shape parameters of this session")
    age_years: float | None = Field(default=None, description="apparent age from the body model")
    height_m: float = Field(gt=0, description="rest-pose standing height, metres")
    height_sd_m: float | None = Field(default=None, ge=0, description="one-SD uncertainty of height_m")
    camera: CameraDocument
    files: dict[str, str] = Field(
        description="format (mcap, usd, bvh, gltf) -> path relative to the subject folder"
    )
    coordinate_frames: list[Literal["camera", "world"]] = Field(
        [CAMERA], description="frames the trajectories are stated in: camera always, world with a calibrated camera and floor"
    )
    world: WorldDocument | None = Field(None, description="the gravity-aligned world frame; null: none was given")
    world_absent: str | None = Field(None, description="why there is no world frame (null when there is one)")


def world_fields(world: WorldFrame | None) -> dict[str, Any]:
    """The :class:`SessionDocument` fields that state a session's world frame, or its absence."""
    if world is None:
        return {"coordinate_frames": [CAMERA], "world": None, "world_absent": NO_WORLD_REASON}
    return {
        "coordinate_frames": [CAMERA, WORLD],
        "world": WorldDocument(world_from_camera=world.matrix.tolist()),
        "world_absent": None,
    }


class SubjectDocument(_Document):
    """``subjects/<pseudonym>/subject.json``: a subject and its sessions."""

    SCHEMA_NAME: ClassVar[str] = "anonymizer.Subject"
    SCHEMA_VERSION: ClassVar[str] = "1.1.0"  # 1.1.0: sessions state their coordinate frames (Session 1.1.0)

    subject_id: str = Field(description="pseudonymous subject id")
    body_model: str = Field(description="body model the parameters belong to")
    pose_bones: list[str] = Field(description="bones whose rotations body_pose holds, in order")
    keypoint_names: list[str] = Field(description="names of the 3D joints and 2D keypoints, in order")
    sessions: list[SessionDocument] = Field(description="sorted by session_id")


_DocumentT = TypeVar("_DocumentT", bound=_Document)

# The models whose JSON Schemas are published in schemas/ (read by anonymizer.pipeline.schemas).
MESSAGE_MODELS: tuple[type[_Document], ...] = (SubjectDocument,)


def schema_id(name: str, version: str) -> str:
    """The ``$id`` of a schema: ``https://anonymizer.invalid/schemas/<name>/<version>``."""
    return f"{SCHEMA_ID_PREFIX}{name}/{version}"



def message_json_schema(model: type[_Document]) -> dict[str, Any]:
    """The JSON schema (draft 2020-12) of a document model, with its ``$id`` and ``title``."""
    schema = model.model_json_schema()
    own_id = schema_id(model.SCHEMA_NAME, model.SCHEMA_VERSION)
    schema["$schema"] = JSON_SCHEMA_DIALECT
    schema["$id"] = own_id
    schema["title"] = model.SCHEMA_NAME
    # A document names its own schema, so a file can be checked without knowing its type.
    schema["properties"] = {"$schema": {"const": own_id}, **schema["properties"]}
    schema["required"] = ["$schema", *schema.get("required", [])]
    return schema


def document_json(document: _Document) -> dict[str, Any]:
    """A document as JSON, with ``"$schema"`` naming its schema's ``$id`` first."""
    return {
        "$schema": schema_id(document.SCHEMA_NAME, document.SCHEMA_VERSION),
        **document.model_dump(mode="json"),
    }


def parse_document(model: type[_DocumentT], payload: Any) -> _DocumentT:
    """A document from its JSON; raises ``ValueError`` when ``"$schema"`` names another schema."""
    if not isinstance(payload, dict):
        raise ValueError(f"{model.SCHEMA_NAME}: not a JSON object")
    expected = schema_id(model.SCHEMA_NAME, model.SCHEMA_VERSION)
    if payload.get("$schema") != expected:
        raise ValueError(f"$schema is {payload.get('$schema')!r}, this code reads {expected!r}")
    return model.model_validate({k: v for k, v in payload.items() if k != "$schema"})
