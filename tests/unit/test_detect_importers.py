"""Keypoint layouts and the importers of COCO, OpenPose BODY_25 and the project's own format."""

from __future__ import annotations

import json

import numpy as np
import pytest

from anonymizer.core.errors import InputError
from anonymizer.core.records import KEYPOINT_NAMES, FrameDetections
from anonymizer.detect.importers import read_anonymizer, read_coco, read_keypoints, read_openpose, write_anonymizer
from anonymizer.detect.layouts import (
    BODY25_TO_KEYPOINTS,
    COCO_WHOLEBODY133_TO_KEYPOINTS,
    HALPE26_TO_KEYPOINTS,
    LAYOUT_SIZES,
    TABLES,
    Layout,
    face_confidence,
    map_keypoints,
    person_from_points,
)

W, H = 640, 480
K = {name: i for i, name in enumerate(KEYPOINT_NAMES)}

BODY25_NAMES = (
    "nose", "neck", "right_shoulder", "right_elbow", "right_wrist", "left_shoulder", "left_elbow", "left_wrist",
    "mid_hip", "right_hip", "right_knee", "right_ankle", "left_hip", "left_knee", "left_ankle",
    "right_eye", "left_eye", "right_ear", "left_ear",
    "left_big_toe", "left_small_toe", "left_heel", "right_big_toe", "right_small_toe", "right_heel",
)  # fmt: skip
WHOLEBODY_FEET = ("left_big_toe", "left_small_toe", "left_heel", "right_big_toe", "right_small_toe", "right_heel")
HALPE26_EXTRA = ("head", "neck", "hip", "left_big_toe", "right_big_toe", "left_small_toe", "right_small_toe", "left_heel", "right_heel")


def _by_name(source_names, table):
    return {KEYPOINT_NAMES[k]: (None if s is None else source_names[s]) for k, s in enumerate(table)}


def test_tables_map_every_point_to_the_same_name():
    assert all(len(t) == 23 for t in TABLES.values())
    assert _by_name(BODY25_NAMES, BODY25_TO_KEYPOINTS) == {n: n for n in KEYPOINT_NAMES}
    wholebody = KEYPOINT_NAMES[:17] + WHOLEBODY_FEET
    assert _by_name(wholebody, COCO_WHOLEBODY133_TO_KEYPOINTS) == {n: n for n in KEYPOINT_NAMES}
    assert _by_name(KEYPOINT_NAMES[:17] + HALPE26_EXTRA, HALPE26_TO_KEYPOINTS) == {n: n for n in KEYPOINT_NAMES}
    for layout, table in TABLES.items():
        used = [i for i in table if i is not None]
        assert len(set(used)) == len(used) and all(0 <= i < LAYOUT_SIZES[layout] for i in used)


def test_missing_points_take_a_stand_in_without_confidence():
    coco = np.column_stack([np.arange(17) * 10.0, np.arange(17) * 5.0, np.full(17, 0.8)])
    mapped = map_keypoints(coco, Layout.COCO17)
    for side in ("left", "right"):
        ankle = mapped[K[f"{side}_ankle"]]
        for point in ("big_toe", "small_toe", "heel"):
            assert mapped[K[f"{side}_{point}"]].tolist() == [ankle[0], ankle[1], 0.0]
    blaze = np.column_stack([np.arange(33) * 3.0, np.arange(33) * 2.0, np.full(33, 1.5)])
    mapped = map_keypoints(blaze, Layout.BLAZEPOSE33)
    assert mapped[K["left_small_toe"]].tolist() == [31 * 3.0, 31 * 2.0, 0.0]  # the big toe (foot_index)
    assert mapped[K["left_big_toe"], 2] == 1.0  # confidences clipped to [0, 1]
    with pytest.raises(ValueError, match=r"\(25, 3\)"):
        map_keypoints(np.zeros((24, 3)), Layout.BODY25)


def test_face_confidences_are_kept():
    points = np.zeros((23, 3))
    points[:, :2] = np.arange(46).reshape(23, 2)
    points[:5, 2] = (0.9, 0.8, 0.8, 0.6, 0.4)
    points[5:, 2] = 1.0
    person = person_from_points(points, W, H)
    assert [kp[2] for kp in person.keypoints[:5]] == [0.9, 0.8, 0.8, 0.6, 0.4]
    assert face_confidence(person) == pytest.approx(0.7)


def _coco_keypoints(offset: float, n: int = 17) -> list[float]:
    values = []
    for k in range(n):
        values += [offset + 3.0 * k, 100.0 + 2.0 * k, 2]
    return values


def test_coco_dataset_form(tmp_path):
    annotations = [
        {"id": 1, "image_id": 20, "keypoints": _coco_keypoints(50), "bbox": [40, 90, 100, 200]},
        {"id": 2, "image_id": 10, "keypoints": _coco_keypoints(300)},
        {"id": 3, "image_id": 10, "keypoints": _coco_keypoints(10)[:-3] + [0, 0, 0] , "num_keypoints": 16},
    ]
    annotations[1]["keypoints"][3 * 5 + 2] = 1  # left shoulder labelled but hidden
    data = {"images": [{"id": 20, "file_name": "frame_10.png"}, {"id": 10, "file_name": "frame_9.png"}], "annotations": annotations}
    path = tmp_path / "clip.json"
    path.write_text(json.dumps(data))
    frames = read_coco(path, W, H)
    assert sorted(frames) == [0, 1]  # frame_9 before frame_10: natural order
    first, hidden_ankle = frames[0]
    assert first.keypoints[K["left_shoulder"]][2] == 0.5 and first.keypoints[K["nose"]] == (300.0, 100.0, 1.0)
    assert hidden_ankle.keypoints[K["right_ankle"]][2] == 0.0
    (boxed,) = frames[1]
    assert boxed.box == (40.0, 90.0, 140.0, 290.0)
    # Every image carrying a frame_id: that is the frame.
    for i, image in enumerate(data["images"]):
        image["frame_id"] = 5 + i
    path.write_text(json.dumps(data))
    assert sorted(read_coco(path, W, H)) == [5, 6]


def test_coco_wholebody_feet_from_either_form(tmp_path):
    foot = [[500.0, 400.0, 2], [510.0, 405.0, 2], [490.0, 395.0, 1], [600.0, 400.0, 2], [610.0, 405.0, 0], [590.0, 395.0, 2]]
    separate = {"image_id": 0, "keypoints": _coco_keypoints(0), "foot_kpts": [v for p in foot for v in p], "score": 0.9}
    separate["keypoints"] = [v if (i % 3) != 2 else 0.8 for i, v in enumerate(separate["keypoints"])]
    separate["foot_kpts"] = [v if (i % 3) != 2 else 0.7 for i, v in enumerate(separate["foot_kpts"])]
    whole = {"image_id": 1, "keypoints": separate["keypoints"] + separate["foot_kpts"] + [0.0] * (110 * 3), "score": 0.8}
    path = tmp_path / "results.json"
    path.write_text(json.dumps([separate, whole]))
    frames = read_coco(path, W, H)
    for frame in (0, 1):
        (person,) = frames[frame]
        points = np.array(person.keypoints)
        assert points[K["left_small_toe"]].tolist() == [510.0, 405.0, 0.7]
        assert points[K["right_heel"]].tolist() == [590.0, 395.0, 0.7]
        assert points[K["nose"], 2] == 0.8
    assert frames[0][0].score == 0.9 and frames[1][0].score == 0.8


def test_coco_problems_are_collected_with_their_place(tmp_path):
    data = {
        "images": [{"id": 1, "file_name": "a.png"}],
        "annotations": [
            {"image_id": 1, "keypoints": _coco_keypoints(0)[:-1]},
            {"image_id": 2, "keypoints": _coco_keypoints(0)},
            {"image_id": 1, "keypoints": _coco_keypoints(0)[:-3] + [1, 1, 7]},
            {"image_id": 1, "keypoints": _coco_keypoints(0, n=20)},
        ],
    }
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(data))
    with pytest.raises(InputError) as info:
        read_coco(path, W, H)
    message = str(info.value)
    assert message.startswith(str(path))
    for expected in ("annotations[0].keypoints: expected a flat list", "annotations[1].image_id: no image with id 2",
                     "annotations[2].keypoints: visibility flags", "annotations[3].keypoints: 20 keypoints fit no known layout"):  # fmt: skip
        assert expected in message
    path.write_text("{not json")
    with pytest.raises(InputError, match="not valid JSON"):
        read_coco(path, W, H)


def _openpose_person(dx: float) -> dict:
    values = []
    for k in range(25):
        values += [dx + k, 200.0 + k, 0.0 if BODY25_NAMES[k] == "left_heel" else 0.6]
    return {"person_id": [-1], "pose_keypoints_2d": values, "face_keypoints_2d": []}


def test_openpose_folder(tmp_path):
    folder = tmp_path / "clip.mp4.openpose"
    folder.mkdir()
    (folder / "clip_000000000003_keypoints.json").write_text(json.dumps({"version": 1.3, "people": [_openpose_person(100), _openpose_person(300)]}))
    (folder / "clip_000000000000_keypoints.json").write_text(json.dumps({"version": 1.3, "people": []}))
    frames = read_openpose(folder, W, H)
    assert sorted(frames) == [3]
    first = np.array(frames[3][0].keypoints)
    for name in KEYPOINT_NAMES:
        source = BODY25_NAMES.index(name)
        assert first[K[name], :2].tolist() == [100.0 + source, 200.0 + source]
    assert first[K["left_heel"], 2] == 0.0 and first[K["right_heel"], 2] == 0.6
    (folder / "clip_000000000004_keypoints.json").write_text(json.dumps({"people": [{"pose_keypoints_2d": [1.0] * 54}]}))
    with pytest.raises(InputError, match="expected 25 BODY_25 keypoints, got 18"):
        read_openpose(folder, W, H)
    with pytest.raises(InputError, match="not a folder"):
        read_openpose(folder / "missing", W, H)


def test_own_format_round_trip_and_errors(tmp_path):
    person = person_from_points(np.column_stack([np.arange(23) * 4.0, np.arange(23) * 3.0, np.linspace(0, 1, 23)]), W, H)
    records = [FrameDetections(frame=0, persons=[person]), FrameDetections(frame=2, persons=[])]
    path = tmp_path / "clip.mp4.keypoints.json"
    write_anonymizer(path, records)
    assert read_keypoints(path, "anonymizer", W, H) == {0: [person], 2: []}
    header, *lines = path.read_text().splitlines()
    bad_header = json.loads(header)
    bad_header["keypoints"] = bad_header["keypoints"][::-1]
    broken = json.loads(lines[0])
    broken["persons"][0]["keypoints"] = broken["persons"][0]["keypoints"][:22]
    broken["persons"][0]["score"] = 3
    path.write_text("\n".join([json.dumps(bad_header), json.dumps(broken), lines[1], lines[1]]) + "\n")
    with pytest.raises(InputError) as info:
        read_anonymizer(path)
    message = str(info.value)
    assert "line 1: keypoints must list" in message and "line 2 persons.0.keypoints" in message
    assert "line 2 persons.0.score" in message and "line 4: frame 2 appears twice" in message
    path.write_text('{"format": "something-else"}\n')
    with pytest.raises(InputError, match="line 1: expected a header"):
        read_anonymizer(path)
