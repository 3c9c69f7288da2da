"""The documents of a release filled from the templates in the repository's ``release/`` folder.

- ``README.md``: the dataset card (``README.md.tmpl``) under front matter built with
  ``huggingface_hub``'s ``DatasetCardData``: licence, tags, task categories, the Parquet config and,
  unless ``gated`` is off, the access form of a gated dataset;
- ``LICENSE.md``: the data licence and the body model's terms (``LICENSE.md.tmpl``);
- ``croissant.json``: Croissant 1.0 JSON-LD built with ``mlcroissant``'s classes from the texts
  of ``croissant.json`` (with the responsible-AI fields), its distribution (every file of the
  release with its SHA-256) and record set (the frame columns).

The card also states the data steward's Ed25519 public key and its fingerprint, the key
``manifest.sig`` verifies under (:mod:`anonymizer.package.signing`); :func:`card_public_key`
reads it back.

The body model decides the licence section (``licences/<body model>.md``): anny's assets are
CC0 and its code Apache-2.0; SMPL-A parameters carry the SMPL and SMIL terms. A body model with
no licence text is refused. Texts a :class:`~anonymizer.package.config.CardConfig` leaves unset
come from ``card-defaults.json``.
"""

from __future__ import annotations

import json
import re
import string
import datetime
from dataclasses import dataclass
from pathlib import Path, PurePosixPath
from typing import Any

from anonymizer.audit.config import Mitigation, ReidConfig
from anonymizer.core.artifacts import FileEntry
from anonymizer.package.config import PackageConfig
from anonymizer.package.errors import ReleaseError
from anonymizer.package.resources import resource_dir
from anonymizer.package.signing import PUBLIC_KEY_FILE, SIGNATURE_FILE, fingerprint

TEMPLATE_DIR = resource_dir("release")
CARD_TEMPLATE = "README.md.tmpl"
LICENSE_TEMPLATE = "LICENSE.md.tmpl"
CROISSANT_TEMPLATE = "croissant.json"
CARD_DEFAULTS = "card-defaults.json"
LICENCE_DIR = "licences"
# Body models whose parameters are usable without a licensed model file.
FREE_BODY_MODELS = frozenset({"anny"})
_RAI_KEYS = ("description", "data_collection", "personal_information", "limitations", "biases", "use_cases", "citation")
_SIZE_CATEGORIES = ((1_000, "n<1K"), (10_000, "1K<n<10K"), (100_000, "10K<n<100K"), (1_000_000, "100K<n<1M"),
                    (10_000_000, "1M<n<10M"), (100_000_000, "10M<n<100M"))  # fmt: skip

# The card's line stating the steward's key; verification reads the key back from it.
_KEY_LINE = "- Ed25519 public key (raw, hex): `{}`"
_KEY_PATTERN = re.compile(r"^- Ed25519 public key \(raw, hex\): `([0-9a-f]{64})`$", re.M)

LOADING_EXAMPLE = '''import anonymizer.release
release = anonymizer.release.open("path/to/release")
subject = next(iter(release.subjects.values()))
session = next(iter(subject.sessions.values()))
motion = session.arrays()  # numpy: motion["body_pose"] is (frames, bones, 3)'''


@dataclass(frozen=True)
class RunFacts:
    """What the documents state of the run that made the release, which its sessions do not hold
    (:func:`~anonymizer.package.assemble.run_facts`). The release's build key holds them, so a
    change of any rebuilds the card."""

    detector: str | None = None  # the run's [keypoints] detector (a DetectorKind value); None: not recorded
    detector_models: tuple[str, ...] = ()  # onnx-topdown: the person detector's and pose model's names, never paths
    audit_flags: tuple[str, ...] | None = None  # the full audit report's flags; None: no full audit built the release
    switched_off: tuple[tuple[str, str], ...] = ()  # (gate, the steward's reason) of each gate switched off

    def key(self) -> dict[str, Any]:
        """Canonical form, for the build key."""
        return {
            "detector": self.detector, "detector_models": list(self.detector_models),
            "audit_flags": list(self.audit_flags) if self.audit_flags is not None else None,
            "switched_off": [list(pair) for pair in sorted(self.switched_off)],
        }


@dataclass(frozen=True)
class ReleaseStats:
    """What the documents say about the release's contents."""

    body_model: str
    n_subjects: int
    n_sessions: int
    n_frames: int
    seconds: float
    fps: tuple[float, ...]
    ages: tuple[float, ...]
    pose_bones: tuple[str, ...]
    keypoint_names: tuple[str, ...]
    phenotype_labels: tuple[str, ...]
    formats: tuple[str, ...]  # of usd, bvh, gltf, video
    waived: dict[str, list[str]]  # subject -> waived gate checks
    override_reason: str | None
    shape_mitigation: ReidConfig | None = None  # what the released shapes underwent; None: not recorded
    public_key: str | None = None  # the steward's raw Ed25519 public key, hex; None: not signed
    world_sessions: int = 0  # sessions with a gravity-aligned world frame (a calibrated camera and floor)
    date_published: datetime.date | None = None  # see release.publication_date; None: none stated
    facts: RunFacts = RunFacts()


def shape_text(mitigation: ReidConfig | None, body_model: str = "anny") -> str:
    """The card's sentence on the generalisation the released shapes underwent.

    An ``smpl-a`` body has no age parameter: its "age band" is the height step alone (SMPL's mean
    shape, ``alpha`` set for the rounded height), and no age is stated.
    """
    if mitigation is None:
        return "**The shape generalisation applied to this release was not recorded.**"
    if mitigation.mitigation is Mitigation.NONE:
        return (
            "**Shapes are not generalised** (mitigation `none`): every session holds the body shape fitted "
            "to its subject, which can link a subject's sessions to one another."
        )
    kept = "each frame's translation keeps the feet where the fit put them."
    if mitigation.mitigation is Mitigation.AGE_BAND and body_model == "smpl-a":
        return (
            "**Shapes are generalised by height** (mitigation `age_band`; an `smpl-a` body has no age parameter, "
            "so its band is the height step alone): every subject's body is SMPL's mean shape (all betas 0) with "
            f"the kid-direction weight `alpha` set so that it stands at its height rounded to {mitigation.height_round_cm:g} cm; "
            "no age is stated. The shape parameters, height, 3D joints, skeletons and mesh videos all show that "
            f"shape, not the fitted one; {kept}"
        )
    if mitigation.mitigation is Mitigation.AGE_BAND:
        edges = ", ".join(f"{e:g}" for e in mitigation.age_bands_years)
        return (
            "**Shapes are generalised by age band** (mitigation `age_band`): every subject's body is its age "
            f"band's neutral template (band edges {edges} years; age at the band's middle), stretched to its "
            f"standing height rounded to {mitigation.height_round_cm:g} cm. The phenotype, height, age, 3D joints, "
            f"skeletons and mesh videos all show that template, not the fitted shape; {kept}"
        )
    parameters = "betas and `alpha`" if body_model == "smpl-a" else "phenotype"
    return (
        f"**Shapes are k-anonymous** (mitigation `k_anonymous`, k = {mitigation.k}): subjects were grouped into "
        f"clusters of at least {mitigation.k} and each holds its cluster's mean {parameters} and the height that "
        f"shape stands. The shape parameters, height, 3D joints, skeletons and mesh videos all show that shape, "
        f"not the fitted one; {kept}"
    )


def world_text(stats: ReleaseStats) -> str:
    """What the card says of the world frame: which sessions have one, and why the others do not."""
    convention = (
        "a gravity-aligned `world` frame: z up (gravity is -z), the floor is z = 0, y the camera's viewing direction "
        "along the floor, x = y cross z, the origin on the floor under the subject's root at the session's first "
        "frame (the frame table's `*_world` columns, the `.npz`'s `*_world` arrays, `world_from_camera` in "
        "`subject.json` and the MCAP's `/tf`)"
    )
    absent = (
        "no gravity-aligned world frame: no calibrated camera and floor were given for them, and none is guessed from the pixels "
        "(`has_world` is false, the `*_world` columns NaN, `coordinate_frames` is `[\"camera\"]`)"
    )
    if stats.world_sessions == 0:
        return f"Positions are in the source camera's frame only: the sessions have {absent}."
    if stats.world_sessions == stats.n_sessions:
        return f"Every session also states its motion in {convention}."
    return (
        f"{stats.world_sessions} of {stats.n_sessions} sessions also state their motion in {convention}; "
        f"the other {stats.n_sessions - stats.world_sessions} have {absent}."
    )


# What each [keypoints] detector is, in the card's and the Croissant file's words.
_DETECTOR_TEXTS = {
    "mediapipe-multipose": "MediaPipe PoseLandmarker (the `mediapipe-multipose` detector: several people a frame)",
    "mediapipe-blazepose": "MediaPipe BlazePose (the `mediapipe-blazepose` detector: the legacy single-person graph)",
    "import": "a detector outside this pipeline (the `import` detector: keypoints read from files beside the sources; "
    "what computed them is not recorded)",
}


def detector_text(facts: RunFacts) -> str:
    """The keypoint detector the run used: its ``[keypoints] detector`` and, for ``onnx-topdown``,
    the models' names."""
    if facts.detector is None:
        return "a keypoint detector this release did not record"
    if facts.detector == "onnx-topdown":
        person, pose = (*facts.detector_models, None, None)[:2]
        named = f" (person detector `{person}`, pose model `{pose}`)" if person and pose else ""
        return f"an ONNX person detector and top-down pose model{named} (the `onnx-topdown` detector)"
    return _DETECTOR_TEXTS.get(facts.detector, f"the `{facts.detector}` detector")


def risks_text(facts: RunFacts) -> str:
    """The card's section on what the audit flagged, and the gates switched off past it."""
    if facts.audit_flags is None:
        text = (
            "None known: no full audit (`anonymizer audit`) built this release, and the audit of `anonymizer run` "
            "does not measure re-identification or action preservation. `anonymizer audit` measures them, rebuilds "
            "the release from its report and lists here what that report flags (such as a shape mitigation that "
            "raised re-identification)."
        )
    elif not facts.audit_flags:
        text = "None: the audit report (`anonymizer audit`) flagged nothing."
    else:
        listed = "\n".join(f"- {flag}" for flag in facts.audit_flags)
        text = f"The audit report (`anonymizer audit`) flags:\n\n{listed}"
    if facts.switched_off:
        named = "; ".join(f"{g.replace('_', ' ')}: {r}" for g, r in sorted(facts.switched_off))
        text += (
            f"\n\nRelease gates switched off by the steward ({named}): no released subject was held to them, "
            "so a risk they measure kept nobody out of this release."
        )
    return text


def risks_summary(facts: RunFacts) -> str:
    """:func:`risks_text` in one line, for the Croissant file's limitations."""
    if facts.audit_flags is None:
        flagged = "none known (no full audit measured re-identification or action preservation for this release)"
    else:
        flagged = "; ".join(facts.audit_flags) or "none"
    off = "".join(f"; gate {g.replace('_', ' ')} switched off: {r}" for g, r in sorted(facts.switched_off))
    return f"Known risks flagged by the audit: {flagged}{off}."


def signature_text(public_key: str | None) -> str:
    """The card's paragraph on the manifest's signature and the key it verifies under."""
    if public_key is None:
        return "**This release is not signed**: nothing but its checksums vouches for it."
    return (
        "The data steward signed the manifest (Ed25519): `{sig}` is the signature of `{manifest}`'s exact "
        "bytes, `{pub}` the steward's public key (PEM):\n\n{line}\n- fingerprint: `{fp}`\n\n"
        "A copy of this card travels with the release and can be rewritten with it: compare the fingerprint "
        "with the one the steward publishes, or pin it (`anonymizer verify --public-key {fp} <folder>`). "
        "Without this package:\n\n```\n"
        "openssl pkeyutl -verify -pubin -inkey {pub} -rawin -in {manifest} -sigfile {sig}\n```"
    ).format(
        sig=SIGNATURE_FILE, pub=PUBLIC_KEY_FILE, manifest="manifest.json",
        line=_KEY_LINE.format(public_key), fp=fingerprint(bytes.fromhex(public_key)),
    )


def card_public_key(text: str) -> str | None:
    """The steward's raw public key (hex) a dataset card states; None when it states none or several."""
    found = _KEY_PATTERN.findall(text)
    return found[0] if len(found) == 1 else None


def template_files(template_dir: Path = TEMPLATE_DIR) -> list[Path]:
    """Every template file, for the release's build key."""
    return sorted(p for p in template_dir.rglob("*") if p.is_file())


def _texts(config: PackageConfig, template_dir: Path) -> dict[str, str]:
    defaults = json.loads((template_dir / CARD_DEFAULTS).read_text(encoding="utf-8"))
    given = config.card.model_dump()
    return {key: given.get(key) or defaults[key] for key in _RAI_KEYS}


def licence_text(body_model: str, template_dir: Path = TEMPLATE_DIR) -> str:
    path = template_dir / LICENCE_DIR / f"{body_model}.md"
    if not path.is_file():
        raise ReleaseError(f"no licence text for body model {body_model!r} ({path.name} in {template_dir})")
    return path.read_text(encoding="utf-8").strip()


def size_category(n_rows: int) -> str:
    for limit, name in _SIZE_CATEGORIES:
        if n_rows < limit:
            return name
    return "n>1T"


def _duration(seconds: float) -> str:
    hours, rest = divmod(round(seconds), 3600)
    minutes, secs = divmod(rest, 60)
    return f"{hours} h {minutes:02d} min" if hours else f"{minutes} min {secs:02d} s"


def _context(config: PackageConfig, stats: ReleaseStats, template_dir: Path) -> dict[str, str]:
    texts = _texts(config, template_dir)
    optional = {
        "npz": "subjects/<subject>/<session>.npz    AMASS-like arrays for np.load: global_orient, body_pose, transl, phenotype and its labels, joints3d, fps, gender, age band, intrinsics",
        "usd": "subjects/<subject>/<session>.usdz   UsdSkel package: skeleton, animation (value clips) and, for anny or with embed_licensed_mesh, the skinned mesh (metres, Y up)",
        "bvh": "subjects/<subject>/<session>.bvh    skeleton animation (metres, Y up)",
        "gltf": "subjects/<subject>/<session>.glb    animated skeleton and, for anny or with embed_licensed_mesh, the skinned mesh (glTF 2.0 binary)",
        "video": "clips/<session>/mesh.mp4           the mesh-only video (H.264, no audio)",
    }
    if stats.waived:
        waivers = "; ".join(f"`{s}`: {', '.join(c)}" for s, c in sorted(stats.waived.items()))
        gate = (
            f"**The steward waived checks for some subjects** ({waivers}), giving as reason: "
            f"{stats.override_reason}. The manifest records every waiver."
        )
    else:
        gate = "No check was waived."
    access = (
        "Access to this dataset is gated: the data steward grants it through the access form of its Hugging Face "
        "page, for research that does not try to identify anyone."
        if config.gated else "Access to this dataset is not gated."
    )
    ages = f"{min(stats.ages):.1f} to {max(stats.ages):.1f} years" if stats.ages else "not estimated"
    return {
        "pretty_name": config.dataset_name,
        "version": config.version,
        "license": config.license,
        "access_text": access,
        "body_model": stats.body_model,
        "size_category": size_category(stats.n_frames),
        "split": config.split,
        "n_subjects": str(stats.n_subjects),
        "n_sessions": str(stats.n_sessions),
        "n_frames": f"{stats.n_frames:,}",
        "duration": _duration(stats.seconds),
        "fps_text": ", ".join(f"{f:g}" for f in stats.fps) or "-",
        "age_text": ages,
        "date_text": stats.date_published.isoformat() if stats.date_published else "no date stated",
        "optional_files": "\n".join(optional[f] for f in stats.formats if f in optional),
        "phenotype_labels": ", ".join(stats.phenotype_labels),
        "n_bones": str(len(stats.pose_bones)),
        "pose_bones": ", ".join(stats.pose_bones),
        "n_keypoints": str(len(stats.keypoint_names)),
        "loading_example": LOADING_EXAMPLE,
        "mesh_note": "" if stats.body_model in FREE_BODY_MODELS else " (this needs the licensed model files)",
        "body_model_licence": licence_text(stats.body_model, template_dir),
        "gate_text": gate,
        "shape_text": shape_text(stats.shape_mitigation, stats.body_model),
        "world_text": world_text(stats),
        "signature_text": signature_text(stats.public_key),
        "detector_text": detector_text(stats.facts),
        "risks_text": risks_text(stats.facts),
        **texts,
    }


# Hugging Face task categories the data serves (the Hub's list): 2D keypoints and 3D pose per frame.
TASK_CATEGORIES = ("keypoint-detection", "other")
GATED_PROMPT = (
    "This dataset holds the motion of children, anonymized into body-model parameters. Access is granted by the "
    "data steward for research that does not try to identify any person in it."
)
GATED_FIELDS = {
    "Name": "text",
    "Affiliation": "text",
    "Intended use": "text",
    "I will not attempt to identify any person in this dataset, nor link it with other data to do so": "checkbox",
    "I will delete my copy when a newer version withdraws a subject": "checkbox",
}


def card_data(config: PackageConfig, stats: ReleaseStats):
    """The card's front matter as ``huggingface_hub``'s :class:`DatasetCardData`."""
    from huggingface_hub import DatasetCardData

    extra: dict[str, Any] = {}
    if config.license == "other":
        extra.update(license_name="release-terms", license_link="LICENSE.md")
    if config.gated:
        extra.update(extra_gated_prompt=GATED_PROMPT, extra_gated_fields=dict(GATED_FIELDS))
    return DatasetCardData(
        pretty_name=config.dataset_name,
        license=config.license,
        tags=["3d-human-pose", "human-motion", "body-mesh", "children", "anonymized", stats.body_model],
        size_categories=[size_category(stats.n_frames)],
        task_categories=list(TASK_CATEGORIES),
        configs=[{"config_name": "default", "data_files": [{"split": config.split, "path": f"data/{config.split}-*.parquet"}]}],
        **extra,
    )


def render_card(config: PackageConfig, stats: ReleaseStats, template_dir: Path = TEMPLATE_DIR) -> str:
    """The dataset card, ``README.md``: ``huggingface_hub``'s :class:`DatasetCard` of
    :func:`card_data` over the template's text."""
    from huggingface_hub import DatasetCard

    template = string.Template((template_dir / CARD_TEMPLATE).read_text(encoding="utf-8"))
    body = template.substitute(_context(config, stats, template_dir))
    return str(DatasetCard(f"---\n{card_data(config, stats).to_yaml()}\n---\n\n{body.lstrip()}"))


def render_licence(config: PackageConfig, stats: ReleaseStats, template_dir: Path = TEMPLATE_DIR) -> str:
    """``LICENSE.md``."""
    template = string.Template((template_dir / LICENSE_TEMPLATE).read_text(encoding="utf-8"))
    return template.substitute(_context(config, stats, template_dir))


def _fill(node: Any, values: dict[str, str]) -> Any:
    """Substitute ``${key}`` in every string of a JSON tree (values are never re-parsed)."""
    if isinstance(node, str):
        return string.Template(node).substitute(values)
    if isinstance(node, list):
        return [_fill(v, values) for v in node]
    if isinstance(node, dict):
        return {k: _fill(v, values) for k, v in node.items()}
    return node


# Croissant data types of the frame columns (arrays are repeated floats).
_COLUMN_TYPES: tuple[tuple[str, str, bool, str], ...] = (
    ("subject_id", "sc:Text", False, "pseudonymous subject id"),
    ("session_id", "sc:Text", False, "pseudonymous session id"),
    ("frame", "sc:Integer", False, "frame index in the clip"),
    ("time_s", "sc:Float", False, "seconds from the clip start"),
    ("body_model", "sc:Text", False, "body model of the parameters"),
    ("phenotype", "sc:Float", True, "body-model shape parameters"),
    ("global_orient", "sc:Float", True, "axis-angle of the body, radians, camera frame"),
    ("transl", "sc:Float", True, "translation, metres, camera frame"),
    ("body_pose", "sc:Float", True, "axis-angle per posed bone (bones x 3), radians"),
    ("joints3d", "sc:Float", True, "3D keypoints (keypoints x 3), metres, camera frame"),
    ("keypoints2d", "sc:Float", True, "2D keypoints (keypoints x 3): x px, y px, confidence"),
    ("has_keypoints", "sc:Boolean", False, "the subject was detected in the frame"),
    ("observed", "sc:Boolean", False, "False where the frame was interpolated"),
    ("joints_observed", "sc:Boolean", True, "per keypoint: the fit used a detection of it (False: out of view, rejected or interpolated)"),
    ("reprojection_error_px", "sc:Float", False, "mean 2D reprojection error, pixels"),
    ("fx", "sc:Float", False, "focal length, pixels"),
    ("fy", "sc:Float", False, "focal length, pixels"),
    ("cx", "sc:Float", False, "principal point, pixels"),
    ("cy", "sc:Float", False, "principal point, pixels"),
    ("image_width", "sc:Integer", False, "pixels"),
    ("image_height", "sc:Integer", False, "pixels"),
    ("has_world", "sc:Boolean", False, "the session has a gravity-aligned world frame (a calibrated camera and floor)"),
    ("global_orient_world", "sc:Float", True, "axis-angle of the body, radians, world frame (z up, floor z = 0); NaN without one"),
    ("transl_world", "sc:Float", True, "translation, metres, world frame; NaN without one"),
    ("joints3d_world", "sc:Float", True, "3D keypoints (keypoints x 3), metres, world frame; NaN without one"),
)


# Media types of a release's files, by suffix (IANA where registered; the formats' own otherwise).
_ENCODINGS = {
    ".parquet": "application/x-parquet", ".mcap": "application/x-mcap", ".usdz": "model/vnd.usdz+zip",
    ".glb": "model/gltf-binary", ".bvh": "application/x-bvh", ".npz": "application/x-npz", ".json": "application/json",
    ".mp4": "video/mp4", ".md": "text/markdown", ".pub": "application/x-pem-file",
}
_DESCRIPTIONS = (
    ("data/", "Parquet shard of the frame table"),
    (".mcap", "session: body parameters, 3D joints, 2D keypoints, camera and Foxglove scene with the posed mesh (MCAP, protobuf)"),
    (".npz", "session: AMASS-like arrays for numpy (pose, translation, phenotype and labels, joints, fps, gender, age band, intrinsics)"),
    (".usdz", "session: UsdSkel skeleton and animation (with anny's mesh)"),
    (".glb", "session: animated skeleton (with anny's skinned mesh), glTF 2.0 binary"),
    (".bvh", "session: skeleton animation, BVH"),
    ("mesh.mp4", "the clip's mesh-only video (H.264, no audio)"),
    ("subject.json", "the subject record: body model, bones, keypoints, sessions"),
    ("schemas/", "JSON Schema of the release's JSON documents"),
)


def _file_description(path: str) -> str:
    return next((text for key, text in _DESCRIPTIONS if path.startswith(key) or path.endswith(key)), "release file")


def render_croissant(
    config: PackageConfig,
    stats: ReleaseStats,
    files: list[FileEntry],
    template_dir: Path = TEMPLATE_DIR,
) -> dict[str, Any]:
    """Croissant JSON-LD of the release, built with ``mlcroissant``'s own classes: the template's
    texts (with the responsible-AI fields), every data file of ``files`` with its digest (shards,
    MCAP, USDZ, GLB, BVH, npz, mesh videos, subject records, schemas: all but the documents at the
    release's root, which the card, licence and key are, and the manifest lists), and the frame table's
    record set. ``datePublished`` is ``stats.date_published`` (the configured ``date_published``, else
    the date the sessions were packaged: :func:`~anonymizer.package.release.publication_date`); there is no ``url``
    unless one is configured (a Hub address is the steward's to choose, not this code's)."""
    import mlcroissant as mlc

    context = _context(config, stats, template_dir)
    licence_url = (
        f"https://spdx.org/licenses/{config.license.upper()}.html" if config.license != "other" else "LICENSE.md"
    )
    values = {
        "name": config.dataset_name,
        "version": config.version,
        "license_url": licence_url,
        "detector_text": context["detector_text"].replace("`", ""),  # plain text, not Markdown
        **{k: context[k] for k in ("body_model", *_RAI_KEYS)},
    }
    texts = _fill(json.loads((template_dir / CROISSANT_TEMPLATE).read_text(encoding="utf-8")), values)
    distribution: list[Any] = [
        mlc.FileObject(
            id=entry.path,
            name=entry.path,
            description=_file_description(entry.path),
            content_url=entry.path,
            content_size=f"{entry.size} B",
            encoding_formats=[_ENCODINGS.get(PurePosixPath(entry.path).suffix, "application/octet-stream")],
            sha256=entry.sha256,
        )
        for entry in files
        if "/" in entry.path  # the data; the release's own documents at its root (card, licence, key) describe it
    ]
    distribution.append(mlc.FileSet(
        id="parquet-shards",
        name="parquet-shards",
        description="the frame table, one row per frame (the Parquet FileObjects above)",
        encoding_formats=["application/x-parquet"],
        includes=[f"data/{config.split}-*.parquet"],
    ))
    kinds = {"sc:Text": mlc.DataType.TEXT, "sc:Integer": mlc.DataType.INTEGER, "sc:Float": mlc.DataType.FLOAT, "sc:Boolean": mlc.DataType.BOOL}
    fields = [
        mlc.Field(
            id=f"frames/{name}",
            name=name,
            description=description + (f" ({', '.join(stats.phenotype_labels)})" if name == "phenotype" else ""),
            data_types=[kinds[kind]],
            repeated=True if repeated else None,
            source=mlc.Source(file_set="parquet-shards", extract=mlc.Extract(column=name)),
        )
        for name, kind, repeated, description in (
            *_COLUMN_TYPES,
            *((f"phenotype_{label}", "sc:Float", False, f"body-model shape parameter {label!r}") for label in stats.phenotype_labels),
        )
    ]
    published = stats.date_published
    metadata = mlc.Metadata(
        name=texts["name"],
        description=texts["description"],
        version=texts["version"],
        license=[texts["license"]],
        url=config.homepage,
        cite_as=texts["citeAs"],
        keywords=texts["keywords"],
        date_published=datetime.datetime(published.year, published.month, published.day) if published else None,
        distribution=distribution,
        record_sets=[mlc.RecordSet(id="frames", name="frames", description="one record per frame of every released session", fields=fields)],
        data_collection=texts["rai:dataCollection"],
        personal_sensitive_information=[texts["rai:personalSensitiveInformation"]],
        data_limitations=[f"{texts['rai:dataLimitations']} {risks_summary(stats.facts)}"],
        data_biases=[texts["rai:dataBiases"]],
        data_use_cases=[texts["rai:dataUseCases"]],
        data_preprocessing_protocol=[texts["rai:dataPreprocessingProtocol"]],
        data_release_maintenance_plan=texts["rai:dataReleaseMaintenancePlan"],
    )
    errors = metadata.issues.errors
    if errors:
        raise ReleaseError(f"Croissant metadata invalid: {'; '.join(sorted(errors))}")
    return metadata.to_json()


def croissant_problems(path: Path) -> list[str]:
    """mlcroissant's validation findings on a Croissant file (errors only)."""
    import mlcroissant

    try:
        mlcroissant.Dataset(jsonld=str(path))
    except mlcroissant.ValidationError as exc:
        return [f"{path.name}: Croissant: {line}" for line in str(exc).splitlines() if line.strip()]
    except (OSError, ValueError) as exc:
        return [f"{path.name}: Croissant: {exc}"]
    return []
