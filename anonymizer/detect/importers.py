"""Keypoints computed elsewhere: COCO keypoint JSON, OpenPose BODY_25 JSON, and our own format.

Every reader returns ``{frame: [Person2D, ...]}`` in the project's 23-point layout, confidence kept
per keypoint (face points included), and raises :class:`~anonymizer.core.errors.InputError` naming
the file and every problem found (up to :data:`MAX_PROBLEMS`), each with its place in the file.

**COCO** (``format = "coco"``), either form:

* a dataset ``{"images": [...], "annotations": [...]}``: frame = the image's position in
  ``images`` sorted by ``file_name`` in natural order (as image folders are ingested), or its
  ``frame_id`` when every image has one. ``keypoints`` are flat (x, y, v) triples with COCO's
  visibility flags, read as confidence 0 (not labelled), 0.5 (labelled, hidden) and 1 (visible),
  unless the annotation has a ``score``, in which case the third values are confidences.
* a results list ``[{"image_id", "keypoints", "score"}, ...]``: frame = ``image_id``; the third
  values are confidences.

17 values per axis is COCO-17 (no feet), 133 COCO-WholeBody; 23 is the project's own order, and
a COCO-WholeBody annotation with a separate ``foot_kpts`` list gets its feet from there. A box is
``bbox`` (x, y, w, h) when given, else around the keypoints.

**OpenPose** (``format = "openpose"``): the folder of per-frame JSON files OpenPose writes
(``--write_json``), each ``{"people": [{"pose_keypoints_2d": [75 floats]}]}`` in BODY_25 order;
frame = the number before ``_keypoints.json`` (e.g. ``clip_000000000012_keypoints.json``), or the
file's position in natural order when the names carry none. OpenPose marks a missing point (0, 0, 0).

**anonymizer** (``format = "anonymizer"``): JSON Lines. The first line is a header
``{"format": "anonymizer.keypoints", "version": 1, "keypoints": [23 names]}`` whose names must be
:data:`~anonymizer.core.records.KEYPOINT_NAMES`; every further line is one
:class:`~anonymizer.core.records.FrameDetections` record (``{"frame": 0, "persons": [{"box":
[x0, y0, x1, y1], "score": s, "keypoints": [[x, y, c], ... 23]}]}``), pixels, confidence 0-1.
"""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import ValidationError

from anonymizer.core.errors import InputError
from anonymizer.core.records import KEYPOINT_NAMES, NUM_KEYPOINTS, FrameDetections, Person2D
from anonymizer.detect.layouts import LAYOUT_SIZES, Layout, map_keypoints, person_from_points

FORMAT_NAME = "anonymizer.keypoints"
FORMAT_VERSION = 1
MAX_PROBLEMS = 20
_COCO_VISIBILITY = {0: 0.0, 1: 0.5, 2: 1.0}
_OPENPOSE_FRAME = re.compile(r"(\d+)_keypoints\.json$")

Detections = dict[int, list[Person2D]]


class _Problems:
    """Collects every problem of one file, then raises them together."""

    def __init__(self, path: Path):
        self.path = path
        self.found: list[str] = []

    def add(self, where: str, problem: str) -> None:
        self.found.append(f"{where}: {problem}" if where else problem)

    def raise_if_any(self) -> None:
        if self.found:
            shown = "; ".join(self.found[:MAX_PROBLEMS])
            more = f" (and {len(self.found) - MAX_PROBLEMS} more)" if len(self.found) > MAX_PROBLEMS else ""
            raise InputError(self.path, shown + more)


def _read_json(path: Path) -> Any:
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise InputError(path, f"cannot read ({exc.strerror or exc})") from exc
    except UnicodeDecodeError as exc:
        raise InputError(path, "not UTF-8 text") from exc
    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        raise InputError(path, f"not valid JSON (line {exc.lineno}, column {exc.colno}: {exc.msg})") from exc


def _natural_key(name: str) -> tuple:
    return tuple(int(part) if part.isdigit() else part.lower() for part in re.split(r"(\d+)", name))


def _triples(values: Any, where: str, problems: _Problems) -> np.ndarray | None:
    if not isinstance(values, list) or len(values) % 3 or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in values):
        problems.add(where, "expected a flat list of numbers, three per keypoint")
        return None
    points = np.asarray(values, dtype=np.float64).reshape(-1, 3)
    if not np.isfinite(points).all():
        problems.add(where, "holds NaN or infinity")
        return None
    return points


def _layout_of(count: int, forced: Layout | None) -> Layout | None:
    if forced is not None:
        return forced if LAYOUT_SIZES[forced] == count else None
    return {17: Layout.COCO17, 133: Layout.COCO_WHOLEBODY133, 26: Layout.HALPE26}.get(count)


def _coco_points(annotation: dict, where: str, visibility_flags: bool, layout: Layout | None, problems: _Problems) -> np.ndarray | None:
    """(23, 3) pixels and confidence of one COCO annotation, or None (problem recorded)."""
    points = _triples(annotation.get("keypoints"), f"{where}.keypoints", problems)
    if points is None:
        return None
    if visibility_flags:
        flags = points[:, 2]
        if not np.isin(flags, list(_COCO_VISIBILITY)).all():
            problems.add(f"{where}.keypoints", "visibility flags must be 0, 1 or 2 (give a 'score' for confidences)")
            return None
        points[:, 2] = [_COCO_VISIBILITY[int(v)] for v in flags]
    if len(points) == NUM_KEYPOINTS and layout is None:
        out = points.copy()
        out[:, 2] = out[:, 2].clip(0, 1)
        return out
    chosen = _layout_of(len(points), layout)
    if chosen is None:
        problems.add(f"{where}.keypoints", f"{len(points)} keypoints fit no known layout (17, 23, 26 or 133)" if layout is None else f"{len(points)} keypoints, layout {layout.value} has {LAYOUT_SIZES[layout]}")
        return None
    if chosen == Layout.COCO17 and "foot_kpts" in annotation:
        feet = _triples(annotation["foot_kpts"], f"{where}.foot_kpts", problems)
        if feet is None or len(feet) != 6:
            if feet is not None:
                problems.add(f"{where}.foot_kpts", f"expected 6 foot keypoints, got {len(feet)}")
            return None
        if visibility_flags:
            if not np.isin(feet[:, 2], list(_COCO_VISIBILITY)).all():
                problems.add(f"{where}.foot_kpts", "visibility flags must be 0, 1 or 2")
                return None
            feet[:, 2] = [_COCO_VISIBILITY[int(v)] for v in feet[:, 2]]
        whole = np.zeros((LAYOUT_SIZES[Layout.COCO_WHOLEBODY133], 3))
        whole[:17], whole[17:23] = points, feet
        return map_keypoints(whole, Layout.COCO_WHOLEBODY133)
    return map_keypoints(points, chosen)


def _coco_box(annotation: dict, where: str, problems: _Problems) -> tuple[float, float, float, float] | None:
    bbox = annotation.get("bbox")
    if bbox is None:
        return None
    if not (isinstance(bbox, list) and len(bbox) == 4 and all(isinstance(v, (int, float)) for v in bbox)) or bbox[2] < 0 or bbox[3] < 0:
        problems.add(f"{where}.bbox", "expected [x, y, width, height] with width, height >= 0")
        return None
    x, y, w, h = (float(v) for v in bbox)
    return (x, y, x + w, y + h)


def read_coco(path: Path, width: int, height: int, layout: Layout | None = None) -> Detections:
    """People per frame from a COCO keypoint file (dataset or results form); see the module docstring."""
    path = Path(path)
    data = _read_json(path)
    problems = _Problems(path)
    out: Detections = {}
    if isinstance(data, list):
        entries = [(f"[{i}]", a, a.get("image_id") if isinstance(a, dict) else None) for i, a in enumerate(data)]
        frame_of = {}
        for where, annotation, image_id in entries:
            if not isinstance(image_id, int) or isinstance(image_id, bool) or image_id < 0:
                problems.add(f"{where}.image_id", "expected a frame number >= 0")
            else:
                frame_of[image_id] = image_id
        visibility_flags = False
    elif isinstance(data, dict) and isinstance(data.get("annotations"), list):
        images = data.get("images")
        if not isinstance(images, list) or not all(isinstance(i, dict) and "id" in i for i in images):
            problems.add("images", "expected a list of images, each with an 'id'")
            problems.raise_if_any()
        if images and all(isinstance(i.get("frame_id"), int) for i in images):
            frame_of = {i["id"]: i["frame_id"] for i in images}
        else:
            ordered = sorted(images, key=lambda i: _natural_key(str(i.get("file_name", i["id"]))))
            frame_of = {image["id"]: index for index, image in enumerate(ordered)}
        entries = [(f"annotations[{i}]", a, a.get("image_id") if isinstance(a, dict) else None) for i, a in enumerate(data["annotations"])]
        visibility_flags = True
    else:
        raise InputError(path, "not a COCO keypoint file: expected {'images', 'annotations'} or a list of results")
    for where, annotation, image_id in entries:
        if not isinstance(annotation, dict):
            problems.add(where, "expected an object")
            continue
        if image_id not in frame_of:
            if isinstance(data, dict):
                problems.add(f"{where}.image_id", f"no image with id {image_id!r}")
            continue
        score = annotation.get("score")
        if score is not None and not isinstance(score, (int, float)):
            problems.add(f"{where}.score", "expected a number")
            continue
        points = _coco_points(annotation, where, visibility_flags and score is None, layout, problems)
        box = _coco_box(annotation, where, problems)
        if points is None:
            continue
        out.setdefault(frame_of[image_id], []).append(person_from_points(points, width, height, score=score, box=box))
    problems.raise_if_any()
    return out


def read_openpose(folder: Path, width: int, height: int) -> Detections:
    """People per frame from a folder of OpenPose BODY_25 JSON files; see the module docstring."""
    folder = Path(folder)
    if not folder.is_dir():
        raise InputError(folder, "not a folder of OpenPose JSON files")
    files = sorted((p for p in folder.iterdir() if p.suffix.lower() == ".json" and p.is_file()), key=lambda p: _natural_key(p.name))
    if not files:
        raise InputError(folder, "holds no .json files")
    numbered = [_OPENPOSE_FRAME.search(p.name) for p in files]
    frames = [int(m.group(1)) for m in numbered] if all(numbered) else list(range(len(files)))
    if len(set(frames)) != len(frames):
        raise InputError(folder, "two files carry the same frame number")
    problems = _Problems(folder)
    out: Detections = {}
    for frame, path in zip(frames, files):
        data = _read_json(path)
        people = data.get("people") if isinstance(data, dict) else None
        if not isinstance(people, list):
            problems.add(path.name, "expected an object with a 'people' list")
            continue
        for i, entry in enumerate(people):
            where = f"{path.name}: people[{i}].pose_keypoints_2d"
            points = _triples(entry.get("pose_keypoints_2d") if isinstance(entry, dict) else None, where, problems)
            if points is None:
                continue
            if len(points) != LAYOUT_SIZES[Layout.BODY25]:
                problems.add(where, f"expected 25 BODY_25 keypoints, got {len(points)} (only BODY_25 is read)")
                continue
            out.setdefault(frame, []).append(person_from_points(map_keypoints(points, Layout.BODY25), width, height))
    problems.raise_if_any()
    return out


def read_anonymizer(path: Path) -> Detections:
    """People per frame from a file in the project's own format; see the module docstring."""
    path = Path(path)
    problems = _Problems(path)
    out: Detections = {}
    try:
        handle = open(path, encoding="utf-8")
    except OSError as exc:
        raise InputError(path, f"cannot read ({exc.strerror or exc})") from exc
    with handle:
        try:
            header_line = handle.readline()
            try:
                header = json.loads(header_line)
            except json.JSONDecodeError:
                raise InputError(path, "line 1: not a JSON header") from None
            if not isinstance(header, dict) or header.get("format") != FORMAT_NAME:
                raise InputError(path, f"line 1: expected a header with \"format\": \"{FORMAT_NAME}\"")
            if header.get("version") != FORMAT_VERSION:
                problems.add("line 1", f"version {header.get('version')!r} is not {FORMAT_VERSION}")
            if header.get("keypoints") != list(KEYPOINT_NAMES):
                problems.add("line 1", "keypoints must list the 23 KEYPOINT_NAMES in order")
            for number, line in enumerate(handle, start=2):
                if not line.strip():
                    continue
                try:
                    record = FrameDetections.model_validate_json(line)
                except ValidationError as exc:
                    for issue in exc.errors():
                        where = ".".join(str(p) for p in issue["loc"])
                        problems.add(f"line {number}" + (f" {where}" if where else ""), issue["msg"])
                    continue
                if record.frame in out:
                    problems.add(f"line {number}", f"frame {record.frame} appears twice")
                    continue
                out[record.frame] = list(record.persons)
        except UnicodeDecodeError:
            raise InputError(path, "not UTF-8 text") from None
    problems.raise_if_any()
    return out


def write_anonymizer(path: Path, frames: list[FrameDetections]) -> None:
    """Write detections in the project's own format (header, then one record per line)."""
    with open(path, "w", encoding="utf-8") as handle:
        handle.write(json.dumps({"format": FORMAT_NAME, "version": FORMAT_VERSION, "keypoints": list(KEYPOINT_NAMES)}) + "\n")
        for frame in frames:
            handle.write(frame.model_dump_json() + "\n")


def read_keypoints(path: Path, format: str, width: int, height: int, layout: Layout | None = None) -> Detections:
    """Dispatch on ``format`` ("coco", "openpose", "anonymizer")."""
    if format == "coco":
        return read_coco(path, width, height, layout)
    if format == "openpose":
        return read_openpose(path, width, height)
    if format == "anonymizer":
        return read_anonymizer(path)
    raise ValueError(f"unknown keypoint format {format!r}")
