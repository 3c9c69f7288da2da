"""The ONNX top-down adapter, on tiny ONNX models built here that really look at the image.

* The "person detector" boxes the bright pixels of its input: mmdeploy-style ``dets`` (1, 1, 5)
  and ``labels`` (1, 1).
* The "pose models" answer, for keypoint k, where the image has colour k: heatmaps (1, 17, 64,
  48) by 4 x 4 pooling (ViTPose style), or SimCC vectors (RTMPose style) by max-projections.

A scene is a white person-shaped rectangle on black with 17 small coloured squares, so the true
box and keypoints are known exactly.
"""

from __future__ import annotations

import itertools

import numpy as np
import pytest

onnx = pytest.importorskip("onnx")
pytest.importorskip("onnxruntime")
from onnx import TensorProto, helper, numpy_helper  # noqa: E402

from anonymizer.core.errors import ModelFileError  # noqa: E402
from anonymizer.core.records import KEYPOINT_NAMES  # noqa: E402
from anonymizer.detect.config import OnnxTopDownConfig  # noqa: E402
from anonymizer.detect.layouts import Layout  # noqa: E402
from anonymizer.detect.onnx_topdown import OnnxTopDownDetector, crop_transform, decode_heatmaps, decode_simcc, letterbox  # noqa: E402

POSE_W, POSE_H = 192, 256
DET_SIZE = 320
# 17 colours of {0, 0.5, 1}^3, none white or black (the scene's own colours).
COLOURS = np.array([c for c in itertools.product((0.0, 0.5, 1.0), repeat=3) if len(set(c)) > 1][:17], dtype=np.float32)


def _model(nodes, inputs, outputs, initializers=()):
    graph = helper.make_graph(nodes, "tiny", inputs, outputs, initializer=list(initializers))
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    onnx.checker.check_model(model)
    return model


def build_detector(path, size=DET_SIZE, threshold=200.0):
    """Boxes pixels brighter than ``threshold`` (mean over channels, 0-255 input)."""
    nodes = [
        helper.make_node("ReduceMean", ["image"], ["grey"], axes=[1], keepdims=0),  # (1, H, W)
        helper.make_node("Greater", ["grey", "threshold"], ["bright"]),
        helper.make_node("Cast", ["bright"], ["mask"], to=TensorProto.FLOAT),
        helper.make_node("ReduceMax", ["mask"], ["cols"], axes=[1], keepdims=0),  # (1, W)
        helper.make_node("ReduceMax", ["mask"], ["rows"], axes=[2], keepdims=0),  # (1, H)
        helper.make_node("ArgMax", ["cols"], ["x0i"], axis=1, keepdims=1),
        helper.make_node("ArgMax", ["cols"], ["x1i"], axis=1, keepdims=1, select_last_index=1),
        helper.make_node("ArgMax", ["rows"], ["y0i"], axis=1, keepdims=1),
        helper.make_node("ArgMax", ["rows"], ["y1i"], axis=1, keepdims=1, select_last_index=1),
        helper.make_node("ReduceMax", ["cols"], ["score"], axes=[1], keepdims=1),
    ]
    for name in ("x0", "y0", "x1", "y1"):
        nodes.append(helper.make_node("Cast", [f"{name}i"], [f"{name}f"], to=TensorProto.FLOAT))
    nodes += [
        helper.make_node("Add", ["x1f", "one"], ["x1e"]),
        helper.make_node("Add", ["y1f", "one"], ["y1e"]),
        helper.make_node("Concat", ["x0f", "y0f", "x1e", "y1e", "score"], ["flat"], axis=1),  # (1, 5)
        helper.make_node("Unsqueeze", ["flat", "axis0"], ["dets"]),  # (1, 1, 5)
        helper.make_node("Mul", ["x0i", "zero"], ["labels"]),  # (1, 1) zeros: class 0, a person
    ]
    model = _model(
        nodes,
        [helper.make_tensor_value_info("image", TensorProto.FLOAT, [1, 3, size, size])],
        [helper.make_tensor_value_info("dets", TensorProto.FLOAT, [1, 1, 5]), helper.make_tensor_value_info("labels", TensorProto.INT64, [1, 1])],
        [
            numpy_helper.from_array(np.array(threshold, np.float32), "threshold"),
            numpy_helper.from_array(np.array(1.0, np.float32), "one"),
            numpy_helper.from_array(np.array([0], np.int64), "axis0"),
            numpy_helper.from_array(np.array(0, np.int64), "zero"),
        ],
    )
    onnx.save(model, path)
    return path


def _colour_response_nodes():
    """(1, 3, H, W) image in [0, 1] -> (1, 17, H, W) response, 1 where a pixel has colour k."""
    return [
        helper.make_node("Unsqueeze", ["image", "axis1"], ["image5"]),  # (1, 1, 3, H, W)
        helper.make_node("Sub", ["image5", "colours"], ["diff"]),  # (1, 17, 3, H, W)
        helper.make_node("Abs", ["diff"], ["adiff"]),
        helper.make_node("ReduceSum", ["adiff", "axis2"], ["dist"], keepdims=0),  # (1, 17, H, W)
        helper.make_node("Mul", ["dist", "sharpness"], ["scaled"]),
        helper.make_node("Sub", ["one", "scaled"], ["raw"]),
        helper.make_node("Relu", ["raw"], ["response"]),
    ]


def _colour_initializers():
    return [
        numpy_helper.from_array(np.array([1], np.int64), "axis1"),
        numpy_helper.from_array(np.array([2], np.int64), "axis2"),
        numpy_helper.from_array(COLOURS.reshape(1, 17, 3, 1, 1), "colours"),
        numpy_helper.from_array(np.array(8.0, np.float32), "sharpness"),
        numpy_helper.from_array(np.array(1.0, np.float32), "one"),
    ]


def build_heatmap_pose(path, batch="N", n_keypoints=17):
    nodes = _colour_response_nodes() + [helper.make_node("AveragePool", ["response"], ["heatmaps"], kernel_shape=[4, 4], strides=[4, 4])]
    model = _model(
        nodes,
        [helper.make_tensor_value_info("image", TensorProto.FLOAT, [batch, 3, POSE_H, POSE_W])],
        [helper.make_tensor_value_info("heatmaps", TensorProto.FLOAT, [batch, n_keypoints, POSE_H // 4, POSE_W // 4])],
        _colour_initializers(),
    )
    onnx.save(model, path)
    return path


def build_simcc_pose(path):
    nodes = _colour_response_nodes() + [
        helper.make_node("ReduceMax", ["response"], ["x_profile"], axes=[2], keepdims=0),  # (1, 17, W)
        helper.make_node("ReduceMax", ["response"], ["y_profile"], axes=[3], keepdims=0),  # (1, 17, H)
        helper.make_node("Resize", ["x_profile", "", "scales"], ["simcc_x"], mode="nearest"),
        helper.make_node("Resize", ["y_profile", "", "scales"], ["simcc_y"], mode="nearest"),
    ]
    model = _model(
        nodes,
        [helper.make_tensor_value_info("image", TensorProto.FLOAT, [1, 3, POSE_H, POSE_W])],
        [helper.make_tensor_value_info("simcc_x", TensorProto.FLOAT, [1, 17, POSE_W * 2]), helper.make_tensor_value_info("simcc_y", TensorProto.FLOAT, [1, 17, POSE_H * 2])],
        _colour_initializers() + [numpy_helper.from_array(np.array([1.0, 1.0, 2.0], np.float32), "scales")],
    )
    onnx.save(model, path)
    return path


def scene(width=640, height=480, box=(250, 90, 370, 410), seed=0):
    """(frame, box, (17, 2) keypoint centres): a white figure with 17 coloured 7 x 7 squares.

    Squares sit on a shuffled grid inside the box, apart from each other: where the crop's
    bilinear warp blends two colours a thin line of a third palette colour can appear, but only a
    whole square fills a heatmap cell.
    """
    frame = np.zeros((height, width, 3), np.uint8)
    x0, y0, x1, y1 = box
    frame[y0:y1, x0:x1] = 255
    rng = np.random.default_rng(seed)
    grid = np.array([(x, y) for x in np.linspace(x0 + 12, x1 - 12, 3) for y in np.linspace(y0 + 12, y1 - 12, 6)])
    points = grid[rng.permutation(len(grid))[:17]].round()
    for colour, (x, y) in zip(COLOURS, points.astype(int)):
        frame[y - 3 : y + 4, x - 3 : x + 4] = (colour * 255).round().astype(np.uint8)
    return frame, box, points


@pytest.fixture(scope="module")
def models(tmp_path_factory):
    folder = tmp_path_factory.mktemp("onnx")
    return {
        "detector": build_detector(folder / "detector.onnx"),
        "heatmap": build_heatmap_pose(folder / "heatmap.onnx"),
        "simcc": build_simcc_pose(folder / "simcc.onnx"),
        "static": build_heatmap_pose(folder / "static.onnx", batch=1),
        "wrong_k": build_heatmap_pose(folder / "wrong_k.onnx", n_keypoints=17),
        "folder": folder,
    }


def _config(models, pose, **overrides):
    base = dict(detector_model=models["detector"], pose_model=models[pose], detector_bgr=False, pose_mean=(0.0, 0.0, 0.0), pose_std=(255.0, 255.0, 255.0))
    base.update(overrides)
    return OnnxTopDownConfig(**base)


@pytest.mark.parametrize("pose", ["heatmap", "simcc", "static"])
def test_top_down_finds_the_box_and_keypoints(models, pose):
    frame, box, points = scene()
    with OnnxTopDownDetector(_config(models, pose)) as detector:
        boxes = detector.person_boxes(frame)
        assert boxes.shape == (1, 5) and boxes[0, 4] == pytest.approx(1.0)
        # The letterbox maps 640 px onto 320: a box edge is right to one input pixel (2 frame px).
        np.testing.assert_allclose(boxes[0, :4], box, atol=2.5)
        (person,) = detector.detect(frame)
    keypoints = np.array(person.keypoints)  # (23, 3)
    # Crop scale: the padded box (1.25 x 320 px tall) onto 256 px, one frame px is 0.64 crop px.
    # A square is 7 frame px wide and its SimCC profile a plateau whose first bin wins, so SimCC
    # lands within the square's half width (3.5 px) plus a pixel; a heatmap cell is 6.25 frame px.
    tolerance = 5.0 if pose != "simcc" else 4.5
    errors = np.linalg.norm(keypoints[:17, :2] - points, axis=1)
    assert errors.max() < tolerance, errors.round(2)
    assert (keypoints[:17, 2] > 0.1).all() and person.score == pytest.approx(1.0)
    feet = [KEYPOINT_NAMES.index(n) for n in ("left_big_toe", "left_heel", "right_small_toe")]
    assert (keypoints[feet, 2] == 0).all()  # COCO-17 has no feet: stand-ins without confidence
    np.testing.assert_allclose(person.box, box, atol=2.5)


def test_nobody_in_an_empty_frame(models):
    with OnnxTopDownDetector(_config(models, "heatmap")) as detector:
        assert detector.detect(np.zeros((480, 640, 3), np.uint8)) == []


def test_several_people_each_get_their_crop(models):
    """The tiny detector boxes all bright pixels; two boxes handed in give two crops' keypoints."""
    frame_a, box_a, points_a = scene(box=(60, 100, 180, 420), seed=1)
    frame_b, box_b, points_b = scene(box=(400, 60, 500, 300), seed=2)
    frame = np.maximum(frame_a, frame_b)
    with OnnxTopDownDetector(_config(models, "simcc")) as detector:
        results = detector.keypoints(frame, np.array([[*box_a, 1.0], [*box_b, 1.0]]))
    assert len(results) == 2
    assert np.linalg.norm(results[0][:, :2] - points_a, axis=1).max() < 4.5
    assert np.linalg.norm(results[1][:, :2] - points_b, axis=1).max() < 4.5


def test_model_problems_are_model_file_errors(models, tmp_path):
    with pytest.raises(ModelFileError, match="no such ONNX model file"):
        OnnxTopDownDetector(_config(models, "heatmap", pose_model=tmp_path / "missing.onnx"))
    garbage = tmp_path / "garbage.onnx"
    garbage.write_bytes(b"not a model")
    with pytest.raises(ModelFileError, match="cannot load"):
        OnnxTopDownDetector(_config(models, "heatmap", detector_model=garbage))
    with pytest.raises(ModelFileError, match="layout halpe26 has 26"):
        OnnxTopDownDetector(_config(models, "wrong_k", layout=Layout.HALPE26))
    with pytest.raises(ModelFileError, match="simcc decoding needs 2"):
        OnnxTopDownDetector(_config(models, "heatmap", decoding="simcc"))


def test_letterbox_crop_and_decoders():
    frame = np.zeros((480, 640, 3), np.uint8)
    canvas, scale = letterbox(frame, 320, 320, 114)
    assert scale == 0.5 and canvas.shape == (320, 320, 3) and (canvas[240:] == 114).all() and (canvas[:240] == 0).all()
    m = crop_transform((100, 100, 200, 300), 192, 256, 1.25)
    corners = np.array([[100, 100, 1], [200, 300, 1]]) @ m.T
    assert corners[0, 1] == pytest.approx(256 * 0.1) and corners[1, 1] == pytest.approx(256 * 0.9)
    assert (corners[0, 0] + corners[1, 0]) / 2 == pytest.approx(96)
    heatmaps = np.zeros((2, 64, 48))
    heatmaps[0, 10, 20] = 0.8
    heatmaps[0, 10, 21] = 0.4  # the right neighbour is higher: a quarter cell right
    heatmaps[1, 0, 0] = 2.0
    decoded = decode_heatmaps(heatmaps, 192, 256)
    np.testing.assert_allclose(decoded[0], [20.25 * 4, 10 * 4, 0.8])
    np.testing.assert_allclose(decoded[1], [0, 0, 1.0])
    simcc_x, simcc_y = np.zeros((1, 384)), np.zeros((1, 512))
    simcc_x[0, 101], simcc_y[0, 40] = 0.9, 0.6
    np.testing.assert_allclose(decode_simcc(simcc_x, simcc_y, 2.0), [[50.5, 20.0, 0.6]])
