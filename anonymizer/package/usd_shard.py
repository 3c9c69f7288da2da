"""A subject's USD shard of one session: a UsdSkel skeleton, its animation and the skinned mesh.

One file per subject and session, ``<session>.usdz``: a USD package (an uncompressed zip that
every USD reader opens as one asset) holding::

    <session>.usdc           root layer: stage metadata, the prims below, the clip metadata
    motion/manifest.usda     value-clip manifest: which attributes the clips animate
    motion/00000.usdc ...    value clips: the SkelAnimation's time samples, ``clip_frames`` each

Prims (default prim ``/Subject``, kind ``component``, asset name = the subject pseudonym)::

    /Subject            SkelRoot; xformOp:rotateX = 180 turns the fit's OpenCV camera frame Y-up
    /Subject/Skeleton   Skeleton: every body-model bone, bind and rest transforms,
                        skel:animationSource -> /Subject/Motion
    /Subject/Motion     SkelAnimation: the root and the posed bones, rotations and translations
                        per frame (and blend-shape weights, with correctives); scales static.
                        Its time samples live in the value clips (``clips`` metadata)
    /Subject/Body       Mesh, stored once in the bind pose, skinned by SkelBindingAPI with every
                        influence of the body model (primvars:skel:jointIndices/jointWeights)
    /Subject/Body/corrective_NNN   BlendShapes (SMPL-A's pose correctives), when the rig has them

**Why value clips.** A USD layer cannot be appended to: authoring every frame into one layer
holds the whole animation in memory until export (about 1.2 KB a frame in USD's containers:
the peak grew by 137 MB from 20,000 to 135,000 frames, ``benchmarks/package.py``). The writer instead authors the samples of
``clip_frames`` frames into one clip layer, saves it and lets it go, so memory holds one clip
whatever the session's length; the root layer references the clips with identity clip times
and a manifest (without one, USD would open every clip to build it). The package is assembled
on close by :func:`write_usdz`, which copies the finished layers in one by one. Readers see
one stage: ``attr.Get(t)`` and UsdSkel resolve through the clips transparently.

**Byte-reproducible.** The same session gives the same bytes on every run: every zip entry is
dated 1980-01-01 00:00 (the zip format's earliest date) with a fixed host system and file mode,
in a fixed order. ``Sdf.ZipFileWriter`` dates each entry with its layer file's modification
time, the packaging time, so it is not used.

The mesh and skeleton are authored once and only the animated joints' transforms per frame, so a
frame costs about 0.5 KB (anny: 17 rotations and translations) where a point cache costs 12
bytes a vertex (~165 KB a frame for anny's 13,718 vertices). Skinning the stage with UsdSkel gives the body model's vertices (tests
check anny and SMPL-A to float32 precision).

**SMPL-A.** The rig of :meth:`~anonymizer.package.rig.SkeletonRig.from_smpl`: 24 joints, rest
transforms at the shaped rest joints, joint rotations equal to the fit's axis-angle (so the
stored pose parameters are recoverable exactly: the root's translation is ``transl`` plus the
pelvis rest joint). SMPL's pose correctives, being linear in ``vec(R - I)`` and applied before
skinning, are UsdSkel blend shapes with animated weights. SMPL's licence forbids redistributing
the model, so by default (``embed_licensed_mesh`` false) an SMPL-A shard holds no mesh, skin or
blend shape: skeleton, animation and the shape parameters (``customData``) only, and meshes
are regenerated from the parameters with the user's own model files
(:mod:`anonymizer.release.meshes`).

``/Subject`` ``customData``: ``bodyModel``, ``bodyShape`` (the shape parameters by name) and
``meshOmitted``. Time code ``t`` is clip frame ``t`` and ``timeCodesPerSecond = fps``, the same
clock as the MCAP shard. Stage metadata: ``metersPerUnit = 1``, ``upAxis = Y``. No timestamps,
user names or source names are authored. Joint names are the body model's bone names with
every character a USD path element cannot hold (``.``, ``-``) replaced by ``_``.
"""

from __future__ import annotations

import functools
import logging
import re
import shutil
import struct
import zipfile
from pathlib import Path

import numpy as np
from pxr import Gf, Kind, Sdf, Tf, Usd, UsdGeom, UsdSkel, UsdValidation, Vt

from anonymizer.core.errors import StageError
from anonymizer.core.hashing import sha256_file
from anonymizer.core.sealing import staging_path
from anonymizer.package.ledger import FileLedger, SealedOutput
from anonymizer.package.rig import SkeletonRig, matrix_to_quat_xyzw
from anonymizer.package.session import FrameBatch, FrameSequence, SessionInfo

logger = logging.getLogger(__name__)

ROOT_PATH = "/Subject"
SKELETON_PATH = "/Subject/Skeleton"
ANIMATION_PATH = "/Subject/Motion"
MESH_PATH = "/Subject/Body"
USD_SUFFIXES = (".usdz", ".usd", ".usda", ".usdc")  # what validate_usd opens
SHARD_SUFFIX = ".usdz"  # what SessionUsdWriter writes
CLIP_FRAMES = 4096  # frames per value clip: memory holds one clip of samples (a few MB)
CLIP_DIR = "motion"
CLIP_PRIM = "/Motion"
MANIFEST_NAME = "manifest.usda"
_ANIMATED = {  # SkelAnimation attributes the clips carry -> value type
    "rotations": Sdf.ValueTypeNames.QuatfArray,
    "translations": Sdf.ValueTypeNames.Float3Array,
}
_BLEND_WEIGHTS = ("blendShapeWeights", Sdf.ValueTypeNames.FloatArray)
USDZ_ALIGNMENT = 64  # bytes: a USDZ entry's data must start at a multiple of it (readers map it)
_USDZ_PAD_FIELD = 0x1986  # the zip extra-field id USD's own packager pads with
_ZIP_EPOCH = (1980, 1, 1, 0, 0, 0)  # the earliest date a zip entry can hold: no packaging time
_LOCAL_HEADER = 30  # bytes of a zip local file header before its name and extra field


def usd_joint_name(bone: str) -> str:
    """A bone name as a USD path element: every character other than ``[A-Za-z0-9_]`` -> ``_``."""
    name = re.sub(r"[^A-Za-z0-9_]", "_", bone)
    if not Sdf.Path.IsValidIdentifier(name):
        raise StageError("package", "usd", f"bone name {bone!r} cannot name a USD joint")
    return name


def joint_paths(rig: SkeletonRig) -> list[str]:
    """UsdSkel joint tokens: each joint's path from the root, e.g. ``root/pelvis_L``."""
    names = [usd_joint_name(n) for n in rig.joint_names]
    if len(set(names)) != len(names):
        raise StageError("package", "usd", "two bone names map to one USD joint name")
    paths: list[str] = []
    for j, name in enumerate(rig.joint_names):
        parent = rig.parents[j]
        paths.append(usd_joint_name(name) if parent < 0 else f"{paths[parent]}/{usd_joint_name(name)}")
    return paths


def _matrices(transforms: np.ndarray) -> Vt.Matrix4dArray:
    """(N, 4, 4) column-vector transforms -> USD's row-vector matrices."""
    return Vt.Matrix4dArray.FromNumpy(np.ascontiguousarray(np.swapaxes(transforms, -1, -2)))


def _clip_name(index: int) -> str:
    return f"{CLIP_DIR}/{index:05d}.usdc"


def blend_shape_names(rig: SkeletonRig) -> list[str]:
    return [f"corrective_{b:03d}" for b in range(rig.n_blend_shapes)]


class SessionUsdWriter(SealedOutput):
    """Context manager writing one session's UsdSkel package (``.usdz``); ``write`` takes batches.

    Args:
        path: the ``.usdz`` to write.
        info: the session.
        rig: the subject's rig; one without a mesh (:meth:`SkeletonRig.without_mesh`) writes
            skeleton and animation only.
        ledger: entered into on close.
        clip_frames: frames per value clip (memory holds one clip's samples).
    """

    def __init__(
        self,
        path: str | Path,
        info: SessionInfo,
        rig: SkeletonRig,
        ledger: FileLedger | None = None,
        clip_frames: int = CLIP_FRAMES,
    ):
        super().__init__(path, ledger)
        if self.path.suffix != SHARD_SUFFIX:
            raise StageError("package", info.session_id, f"USD shard suffix must be {SHARD_SUFFIX}")
        if len(rig.animated) != len(info.pose_bones) + 1:
            raise StageError("package", info.session_id, "the rig does not pose the session's bones")
        if clip_frames < 1:
            raise StageError("package", info.session_id, "clip_frames must be positive")
        self.tmp = staging_path(self.path, keep_suffix=True)  # USD picks its format by the suffix
        self.info = info
        self.rig = rig
        self.clip_frames = clip_frames
        self.n_clips = -(-info.n_frames // clip_frames)
        self.root_name = f"{self.path.stem}.usdc"
        self._sequence = FrameSequence(info)
        self._parts_dir = self.path.with_name(self.path.name + ".parts")
        self._clip: Sdf.Layer | None = None
        self._clip_index = -1
        self._attributes: dict[str, Sdf.Path] = {}

    def _open(self) -> None:
        if self._parts_dir.exists():
            shutil.rmtree(self._parts_dir)
        (self._parts_dir / CLIP_DIR).mkdir(parents=True)
        self._write_manifest()

    def _animated_attributes(self) -> dict[str, Sdf.ValueTypeName]:
        out = dict(_ANIMATED)
        if self.rig.n_blend_shapes:
            out[_BLEND_WEIGHTS[0]] = _BLEND_WEIGHTS[1]
        return out

    def _clip_layer(self, path: Path) -> Sdf.Layer:
        """A new layer holding ``/Motion`` with the animated attributes declared."""
        layer = Sdf.Layer.Find(str(path))  # still registered when a writer of this path failed
        if layer:
            layer.Clear()
        else:
            layer = Sdf.Layer.CreateNew(str(path))
        prim = Sdf.PrimSpec(layer, CLIP_PRIM[1:], Sdf.SpecifierOver)
        self._attributes = {}
        for name, value_type in self._animated_attributes().items():
            Sdf.AttributeSpec(prim, name, value_type, Sdf.VariabilityVarying)
            self._attributes[name] = Sdf.Path(f"{CLIP_PRIM}.{name}")
        return layer

    def _write_manifest(self) -> None:
        layer = self._clip_layer(self._parts_dir / CLIP_DIR / MANIFEST_NAME)
        if not layer.Save():
            raise StageError("package", self.info.session_id, "cannot save the USD clip manifest")

    def _next_clip(self) -> None:
        self._close_clip()
        self._clip_index += 1
        self._clip = self._clip_layer(self._parts_dir / _clip_name(self._clip_index))

    def _close_clip(self) -> None:
        if self._clip is not None:
            if not self._clip.Save():
                raise StageError("package", self.info.session_id, f"cannot save USD clip {self._clip_index}")
            self._clip = None  # the layer registry lets it go: memory holds one clip

    def write(self, batch: FrameBatch) -> None:
        """Sample the animated joints' local transforms at each frame of the batch."""
        assert self._parts_dir.exists(), "use as a context manager"
        self._sequence.admit(batch)
        local = self.rig.local_transforms(batch.global_orient, batch.transl, batch.body_pose)  # (T, A, 4, 4)
        quats = matrix_to_quat_xyzw(local[..., :3, :3]).astype(np.float32)  # (T, A, 4)
        translations = local[..., :3, 3].astype(np.float32)  # (T, A, 3) metres
        weights = self.rig.blend_weights(batch.body_pose).astype(np.float32) if self.rig.n_blend_shapes else None
        first = self.info.first_frame
        for i, frame in enumerate(batch.frame.tolist()):
            if (frame - first) // self.clip_frames != self._clip_index:
                self._next_clip()
            layer = self._clip
            assert layer is not None
            layer.SetTimeSample(self._attributes["rotations"], frame, Vt.QuatfArray.FromNumpy(quats[i]))
            layer.SetTimeSample(self._attributes["translations"], frame, Vt.Vec3fArray.FromNumpy(translations[i]))
            if weights is not None:
                layer.SetTimeSample(self._attributes["blendShapeWeights"], frame, Vt.FloatArray.FromNumpy(weights[i]))

    def _finish(self) -> tuple[int, str]:
        self._sequence.require_complete()
        try:
            self._close_clip()
            root = self._parts_dir / self.root_name
            self._write_root(root)
            # The root layer comes first: a package's default layer is its first file.
            files = [(root, self.root_name), (self._parts_dir / CLIP_DIR / MANIFEST_NAME, f"{CLIP_DIR}/{MANIFEST_NAME}")]
            files += [(self._parts_dir / _clip_name(k), _clip_name(k)) for k in range(self.n_clips)]
            try:
                write_usdz(self.tmp, files)
            except (OSError, zipfile.LargeZipFile) as exc:
                raise StageError("package", self.info.session_id, f"cannot write {self.tmp.name} ({exc})") from exc
        finally:
            shutil.rmtree(self._parts_dir, ignore_errors=True)
        size = self.tmp.stat().st_size
        logger.debug("wrote %s: %d frames in %d clips, %d bytes", self.path.name, self.info.n_frames, self.n_clips, size)
        return size, sha256_file(self.tmp)

    def _abort(self) -> None:
        self._clip = None
        shutil.rmtree(self._parts_dir, ignore_errors=True)

    def _write_root(self, path: Path) -> None:
        info, rig = self.info, self.rig
        layer = Sdf.Layer.CreateAnonymous(".usdc")
        stage = Usd.Stage.Open(layer)  # prims expire with their stage
        UsdGeom.SetStageMetersPerUnit(stage, 1.0)
        UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y)
        stage.SetTimeCodesPerSecond(info.fps)
        stage.SetFramesPerSecond(info.fps)
        stage.SetStartTimeCode(info.first_frame)
        stage.SetEndTimeCode(info.first_frame + info.n_frames - 1)

        root = UsdSkel.Root.Define(stage, ROOT_PATH)
        stage.SetDefaultPrim(root.GetPrim())
        model = Usd.ModelAPI(root.GetPrim())
        model.SetKind(Kind.Tokens.component)
        model.SetAssetName(info.subject_id)
        root.AddRotateXOp().Set(180.0)  # OpenCV camera frame (y down, z forward) -> Y up
        root.GetPrim().SetCustomData({
            "bodyModel": rig.body_model,
            "bodyShape": {k: float(v) for k, v in info.phenotype.items()},
            "meshOmitted": not rig.has_mesh,
        })

        paths = joint_paths(rig)
        skeleton = UsdSkel.Skeleton.Define(stage, SKELETON_PATH)
        skeleton.CreateJointsAttr(Vt.TokenArray(paths))
        skeleton.CreateJointNamesAttr(Vt.TokenArray([usd_joint_name(n) for n in rig.joint_names]))
        skeleton.CreateBindTransformsAttr(_matrices(rig.bind_world))
        skeleton.CreateRestTransformsAttr(_matrices(rig.reference_local))

        animation = UsdSkel.Animation.Define(stage, ANIMATION_PATH)
        animation.CreateJointsAttr(Vt.TokenArray([paths[j] for j in rig.animated]))
        animation.CreateScalesAttr(Vt.Vec3hArray.FromNumpy(np.ones((len(rig.animated), 3), np.float16)))
        animation.CreateRotationsAttr()  # values: the clips
        animation.CreateTranslationsAttr()
        shapes = blend_shape_names(rig)
        if shapes:
            animation.CreateBlendShapesAttr(Vt.TokenArray(shapes))
            animation.CreateBlendShapeWeightsAttr()
        UsdSkel.BindingAPI.Apply(skeleton.GetPrim()).CreateAnimationSourceRel().SetTargets(
            [Sdf.Path(ANIMATION_PATH)]
        )
        self._author_clips(animation.GetPrim())
        if rig.has_mesh:
            self._author_mesh(stage, shapes)
        if not layer.Export(str(path)):
            raise StageError("package", info.session_id, f"USD export to {path.name} failed")

    def _author_clips(self, prim: Usd.Prim) -> None:
        clips = Usd.ClipsAPI(prim)
        starts = [self.info.first_frame + k * self.clip_frames for k in range(self.n_clips)]
        last = self.info.first_frame + self.info.n_frames - 1
        ends = [min(s + self.clip_frames - 1, last) for s in starts]
        clips.SetClipAssetPaths([Sdf.AssetPath(f"./{_clip_name(k)}") for k in range(self.n_clips)])
        clips.SetClipManifestAssetPath(Sdf.AssetPath(f"./{CLIP_DIR}/{MANIFEST_NAME}"))
        clips.SetClipPrimPath(CLIP_PRIM)
        clips.SetClipActive([Gf.Vec2d(s, k) for k, s in enumerate(starts)])
        # Identity clip times: a clip's samples are authored at stage times.
        times = []
        for s, e in zip(starts, ends):
            times += [Gf.Vec2d(s, s)] + ([Gf.Vec2d(e, e)] if e > s else [])
        clips.SetClipTimes(times)

    def _author_mesh(self, stage: Usd.Stage, shapes: list[str]) -> None:
        rig = self.rig
        assert rig.rest_vertices is not None and rig.faces is not None
        assert rig.skin_weights is not None and rig.skin_joints is not None
        mesh = UsdGeom.Mesh.Define(stage, MESH_PATH)
        mesh.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)
        faces = rig.faces.astype(np.int32)
        mesh.CreateFaceVertexCountsAttr(Vt.IntArray.FromNumpy(np.full(len(faces), 3, np.int32)))
        mesh.CreateFaceVertexIndicesAttr(Vt.IntArray.FromNumpy(faces.reshape(-1)))
        points = rig.rest_vertices.astype(np.float32)
        mesh.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(points))
        mesh.CreateExtentAttr(Vt.Vec3fArray.FromNumpy(np.stack([points.min(0), points.max(0)])))
        binding = UsdSkel.BindingAPI.Apply(mesh.GetPrim())
        binding.CreateSkeletonRel().SetTargets([Sdf.Path(SKELETON_PATH)])
        influences = rig.skin_weights.shape[1]
        binding.CreateJointIndicesPrimvar(False, influences).Set(
            Vt.IntArray.FromNumpy(rig.skin_joints.astype(np.int32).reshape(-1))
        )
        binding.CreateJointWeightsPrimvar(False, influences).Set(
            Vt.FloatArray.FromNumpy(rig.skin_weights.astype(np.float32).reshape(-1))
        )
        binding.CreateGeomBindTransformAttr(Gf.Matrix4d(1.0))
        if shapes:
            assert rig.blend_shapes is not None
            targets = []
            for name, offsets in zip(shapes, rig.blend_shapes):
                shape = UsdSkel.BlendShape.Define(stage, f"{MESH_PATH}/{name}")
                shape.CreateOffsetsAttr(Vt.Vec3fArray.FromNumpy(offsets.astype(np.float32)))
                targets.append(shape.GetPath())
            binding.CreateBlendShapesAttr(Vt.TokenArray(shapes))
            binding.CreateBlendShapeTargetsRel().SetTargets(targets)


def write_usdz(target: Path, files: list[tuple[Path, str]]) -> None:
    """Write a USDZ package of ``files`` (local file, name inside), in that order.

    A USDZ is a zip whose entries are stored uncompressed with their data aligned to
    :data:`USDZ_ALIGNMENT` bytes; each local header is padded to it with an extra field, as USD's
    packager does. Entry dates, host system and attributes are fixed, so the bytes depend on the
    files' names and contents only. No zip64: USD's reader has none, so a package over 4 GiB
    raises ``zipfile.LargeZipFile`` instead of being unreadable.
    """
    offset = 0  # of the next local header: the archive holds only what this loop writes
    with zipfile.ZipFile(target, "w", compression=zipfile.ZIP_STORED, allowZip64=False) as archive:
        for local, inside in files:
            entry = zipfile.ZipInfo(inside, date_time=_ZIP_EPOCH)
            entry.compress_type = zipfile.ZIP_STORED
            entry.create_system = 0
            entry.external_attr = 0o600 << 16  # a regular file, as zipfile would set for a zero here
            entry.file_size = local.stat().st_size
            name_size = len(inside.encode("utf-8"))
            pad = -(offset + _LOCAL_HEADER + name_size + 4) % USDZ_ALIGNMENT
            entry.extra = struct.pack("<HH", _USDZ_PAD_FIELD, pad) + bytes(pad)
            with open(local, "rb") as source, archive.open(entry, "w") as sink:
                shutil.copyfileobj(source, sink, 1 << 20)
            assert entry.header_offset == offset and not entry.flag_bits & 0x08, "a seekable, stored zip entry"
            offset += _LOCAL_HEADER + name_size + len(entry.extra) + entry.file_size


def skinned_points(path: str | Path, frame: int) -> np.ndarray:
    """(V, 3) mesh points of a shard at ``frame`` as UsdSkel deforms them, in the stage's frame.

    Computed by USD itself: blend shapes by ``UsdSkel.BlendShapeQuery``, then skinning by
    ``UsdSkel.SkinningQuery``; then moved to world space (Y up).
    """
    stage = Usd.Stage.Open(str(path))
    cache = UsdSkel.Cache()
    root = UsdSkel.Root(stage.GetPrimAtPath(ROOT_PATH))
    cache.Populate(root, Usd.TraverseInstanceProxies())
    skel_query = cache.GetSkelQuery(UsdSkel.Skeleton(stage.GetPrimAtPath(SKELETON_PATH)))
    mesh_prim = stage.GetPrimAtPath(MESH_PATH)
    if not mesh_prim:
        raise StageError("package", str(path), "the shard holds no mesh")
    skinning = cache.GetSkinningQuery(mesh_prim)
    time = Usd.TimeCode(frame)
    transforms = skel_query.ComputeSkinningTransforms(time)
    points = UsdGeom.Mesh(mesh_prim).GetPointsAttr().Get(time)
    if skinning.HasBlendShapes():
        weights = skel_query.GetAnimQuery().ComputeBlendShapeWeights(time)
        mapper = skinning.GetBlendShapeMapper()
        if mapper is not None and not mapper.IsNull():
            weights = mapper.Remap(weights)
        shapes = UsdSkel.BlendShapeQuery(UsdSkel.BindingAPI(mesh_prim))
        sub_weights, shape_indices, sub_indices = shapes.ComputeSubShapeWeights(weights)
        if not shapes.ComputeDeformedPoints(
            sub_weights, shape_indices, sub_indices, shapes.ComputeBlendShapePointIndices(),
            shapes.ComputeSubShapePointOffsets(), points,
        ):
            raise StageError("package", str(path), "UsdSkel could not apply the blend shapes")
    if not skinning.ComputeSkinnedPoints(transforms, points, time):
        raise StageError("package", str(path), "UsdSkel could not skin the mesh")
    to_world = np.array(UsdGeom.Xformable(root.GetPrim()).ComputeLocalToWorldTransform(time))  # row-vector
    skinned = np.array(points, dtype=np.float64)
    return skinned @ to_world[:3, :3] + to_world[3, :3]


@functools.cache
def _validation_context() -> UsdValidation.ValidationContext:
    validators = UsdValidation.ValidationRegistry().GetOrLoadAllValidators()
    return UsdValidation.ValidationContext(validators)


def validate_usd(path: str | Path, expected_frames: int | None = None) -> list[str]:
    """Open a USD file, run every registered ``UsdValidation`` validator and our own checks.

    Ours: ``metersPerUnit`` 1, ``upAxis`` Y, a default prim, a skeleton whose animation and
    skinned mesh (unless ``customData`` says ``meshOmitted``) UsdSkel resolves, every value clip
    resolving to a layer, and, given ``expected_frames``, a time range of that many frames. Returns one message per error (opening errors included);
    validator warnings are only logged.
    """
    path = Path(path)
    if not path.is_file():
        return [f"{path}: missing"]
    mark = Tf.Error.Mark()
    try:
        stage = Usd.Stage.Open(str(path), Usd.Stage.LoadAll)
    except Tf.ErrorException as exc:
        return [f"{path}: cannot open: {str(exc).strip()}"]
    if stage is None:
        return [f"{path}: cannot open"]
    problems = [f"{path}: {error.commentary}" for error in mark.GetErrors()]
    mark.Clear()
    for error in _validation_context().Validate(stage):
        if error.HasNoError():
            continue
        text = f"{path}: {error.GetIdentifier()}: {error.GetMessage()}"
        if error.GetType() == UsdValidation.ValidationErrorType.Error:
            problems.append(text)
        else:
            logger.info("%s", text)
    if UsdGeom.GetStageMetersPerUnit(stage) != 1.0:
        problems.append(f"{path}: metersPerUnit is {UsdGeom.GetStageMetersPerUnit(stage)}, not 1")
    if UsdGeom.GetStageUpAxis(stage) != UsdGeom.Tokens.y:
        problems.append(f"{path}: upAxis is {UsdGeom.GetStageUpAxis(stage)}, not Y")
    if not stage.GetDefaultPrim():
        problems.append(f"{path}: no default prim")
    problems.extend(_skel_problems(path, stage))
    problems.extend(_clip_problems(path, stage))
    if expected_frames is not None:
        frames = int(stage.GetEndTimeCode() - stage.GetStartTimeCode()) + 1
        if frames != expected_frames:
            problems.append(f"{path}: time range of {frames} frames, the session has {expected_frames}")
    return problems


def _clip_problems(path: Path, stage: Usd.Stage) -> list[str]:
    """Clip layers that do not resolve (a package missing a part); no clip is opened."""
    problems = []
    for prim in stage.Traverse():
        clips = Usd.ClipsAPI(prim)
        for clip_set in (clips.GetClips() or {}):
            authored = clips.GetClipAssetPaths(clip_set) or []
            resolved = clips.ComputeClipAssetPaths(clip_set) or []
            for asset, found in zip(authored, resolved):
                if not found.resolvedPath:
                    problems.append(f"{path}: value clip {asset.path} of {prim.GetPath()} does not resolve")
    return problems


def _skel_problems(path: Path, stage: Usd.Stage) -> list[str]:
    root_prim = stage.GetPrimAtPath(ROOT_PATH)
    if not root_prim or not root_prim.IsA(UsdSkel.Root):
        return [f"{path}: no SkelRoot at {ROOT_PATH}"]
    cache = UsdSkel.Cache()
    cache.Populate(UsdSkel.Root(root_prim), Usd.TraverseInstanceProxies())
    skeleton = UsdSkel.Skeleton(stage.GetPrimAtPath(SKELETON_PATH))
    if not skeleton:
        return [f"{path}: no Skeleton at {SKELETON_PATH}"]
    skel_query = cache.GetSkelQuery(skeleton)
    problems = []
    if not skel_query:
        problems.append(f"{path}: UsdSkel cannot resolve the skeleton")
    elif not skel_query.GetAnimQuery():
        problems.append(f"{path}: the skeleton has no animation")
    mesh = stage.GetPrimAtPath(MESH_PATH)
    if root_prim.GetCustomDataByKey("meshOmitted"):
        if mesh:
            problems.append(f"{path}: a mesh at {MESH_PATH} although customData says meshOmitted")
    elif not mesh or not cache.GetSkinningQuery(mesh):
        problems.append(f"{path}: no skinned mesh at {MESH_PATH}")
    return problems
