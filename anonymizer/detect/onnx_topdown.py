"""Top-down keypoints with ONNX models: a person detector, then a pose model on each person's crop.

Both models are local files the user names (nothing is downloaded, ever): any detector exported
the way mmdeploy exports YOLOX or RTMDet, and a ViTPose / SimpleBaseline (heatmaps) or RTMPose
(SimCC) pose model; see :class:`~anonymizer.detect.config.OnnxTopDownConfig` for the tensors.

Decoding (the project's choice, kept simple and documented):

* Crop: the person's box is enlarged by ``box_padding`` and widened or heightened to the pose
  model's aspect ratio around its centre, then warped (bilinear, zero border) to the input size.
* Heatmaps (1, K, h', w'): each keypoint at its heatmap's arg-max, moved a quarter cell towards
  the higher neighbour on each axis (the classic MSRA refinement), at ``cell * input / heatmap``
  input pixels; confidence = the peak value clipped to [0, 1].
* SimCC (1, K, w * r), (1, K, h * r): x and y at each vector's arg-max divided by ``r``;
  confidence = the smaller of the two peaks, clipped to [0, 1] (as mmpose does).
* Keypoints go back through the inverse warp into frame pixels and through the layout table
  onto the project's 23 points; the person's score is the detector's.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from anonymizer.core.errors import ModelFileError
from anonymizer.core.records import Person2D
from anonymizer.detect.base import DetectorBase, check_frame
from anonymizer.detect.config import OnnxTopDownConfig
from anonymizer.detect.layouts import LAYOUT_SIZES, map_keypoints, person_from_points

logger = logging.getLogger(__name__)


def _session(path: Path, threads: int):
    path = Path(path)
    if not path.is_file():
        raise ModelFileError(path, "no such ONNX model file")
    try:
        import onnxruntime
    except ImportError as exc:
        raise ModelFileError(path, f"onnxruntime cannot be imported ({exc})") from exc
    options = onnxruntime.SessionOptions()
    options.intra_op_num_threads = threads
    options.inter_op_num_threads = 1
    options.log_severity_level = 3
    try:
        return onnxruntime.InferenceSession(str(path), sess_options=options, providers=["CPUExecutionProvider"])
    except Exception as exc:  # onnxruntime raises its own exception types
        raise ModelFileError(path, f"onnxruntime cannot load the model ({type(exc).__name__}: {exc})") from exc


def _static_hw(shape, path: Path, what: str, given: tuple[int, int] | None) -> tuple[int, int]:
    """(width, height) of a (1, 3, H, W) input: the model's own when static, else ``given``."""
    if len(shape) != 4 or (isinstance(shape[1], int) and shape[1] != 3):
        raise ModelFileError(path, f"the {what} must take one (1, 3, H, W) image, its input is {list(shape)}")
    if given is not None:
        return given
    height, width = shape[2], shape[3]
    if not (isinstance(height, int) and isinstance(width, int)):
        raise ModelFileError(path, f"the {what}'s input size is dynamic ({list(shape)}): give it in the config")
    return width, height


def _to_tensor(image_rgb: np.ndarray, mean, std, bgr: bool) -> np.ndarray:
    """(H, W, 3) uint8 RGB -> (1, 3, H, W) float32 normalised."""
    image = image_rgb[..., ::-1] if bgr else image_rgb
    tensor = (image.astype(np.float32) - np.asarray(mean, np.float32)) / np.asarray(std, np.float32)
    return np.ascontiguousarray(tensor.transpose(2, 0, 1)[None])


def letterbox(frame_rgb: np.ndarray, width: int, height: int, pad_value: float) -> tuple[np.ndarray, float]:
    """Resize keeping the aspect ratio into the top-left of a (height, width) canvas.

    Returns:
        the (height, width, 3) uint8 canvas and the scale (canvas pixels per frame pixel).
    """
    import cv2

    h, w = frame_rgb.shape[:2]
    scale = min(width / w, height / h)
    new_w, new_h = max(1, int(round(w * scale))), max(1, int(round(h * scale)))
    canvas = np.full((height, width, 3), int(round(pad_value)), np.uint8)
    canvas[:new_h, :new_w] = cv2.resize(frame_rgb, (new_w, new_h), interpolation=cv2.INTER_LINEAR)
    return canvas, scale


def crop_transform(box, input_w: int, input_h: int, padding: float) -> np.ndarray:
    """(2, 3) affine from frame pixels into a pose model's input, for one person's box."""
    x0, y0, x1, y1 = box
    cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
    bw, bh = max(x1 - x0, 1.0), max(y1 - y0, 1.0)
    aspect = input_w / input_h
    if bw > aspect * bh:
        bh = bw / aspect
    else:
        bw = bh * aspect
    bw, bh = bw * padding, bh * padding
    sx, sy = input_w / bw, input_h / bh
    return np.array([[sx, 0.0, input_w / 2 - sx * cx], [0.0, sy, input_h / 2 - sy * cy]])


def decode_heatmaps(heatmaps: np.ndarray, input_w: int, input_h: int) -> np.ndarray:
    """(K, h, w) heatmaps -> (K, 3) x, y in input pixels and confidence; see the module docstring."""
    k, h, w = heatmaps.shape
    flat = heatmaps.reshape(k, -1)
    index = flat.argmax(1)
    peak = flat[np.arange(k), index]
    ys, xs = np.divmod(index, w)
    px, py = xs.astype(np.float64), ys.astype(np.float64)
    for j in range(k):
        x, y = xs[j], ys[j]
        if 0 < x < w - 1:
            px[j] += 0.25 * np.sign(heatmaps[j, y, x + 1] - heatmaps[j, y, x - 1])
        if 0 < y < h - 1:
            py[j] += 0.25 * np.sign(heatmaps[j, y + 1, x] - heatmaps[j, y - 1, x])
    return np.column_stack([px * input_w / w, py * input_h / h, np.clip(peak, 0.0, 1.0)])


def decode_simcc(simcc_x: np.ndarray, simcc_y: np.ndarray, split_ratio: float) -> np.ndarray:
    """(K, Wx), (K, Wy) SimCC vectors -> (K, 3) x, y in input pixels and confidence."""
    x_index, y_index = simcc_x.argmax(1), simcc_y.argmax(1)
    x_peak, y_peak = simcc_x.max(1), simcc_y.max(1)
    return np.column_stack([x_index / split_ratio, y_index / split_ratio, np.clip(np.minimum(x_peak, y_peak), 0.0, 1.0)])


class OnnxTopDownDetector(DetectorBase):
    """Person boxes from an ONNX detector, keypoints from an ONNX top-down pose model.

    Args:
        config: model files and their pre- and post-processing.
        min_detection_confidence: person boxes below this score are dropped.
        min_keypoint_confidence: keypoint confidences below this become 0.
    Raises:
        ModelFileError: a model file is missing, not loadable, or its tensors do not fit.
    """

    def __init__(self, config: OnnxTopDownConfig, *, min_detection_confidence: float = 0.5, min_keypoint_confidence: float = 0.0):
        self.config = config
        self.min_detection_confidence = min_detection_confidence
        self.min_keypoint_confidence = min_keypoint_confidence
        self._detector = _session(config.detector_model, config.threads)
        self._pose = _session(config.pose_model, config.threads)
        det_inputs, pose_inputs = self._detector.get_inputs(), self._pose.get_inputs()
        if len(det_inputs) != 1 or len(pose_inputs) != 1:
            bad = config.detector_model if len(det_inputs) != 1 else config.pose_model
            raise ModelFileError(bad, "the model must have exactly one input")
        self._det_input = det_inputs[0].name
        self._pose_input = pose_inputs[0].name
        self.detector_size = _static_hw(det_inputs[0].shape, config.detector_model, "person detector", config.detector_input_size)
        self.pose_size = _static_hw(pose_inputs[0].shape, config.pose_model, "pose model", config.pose_input_size)
        self._pose_batch = not isinstance(pose_inputs[0].shape[0], int)
        outputs = self._pose.get_outputs()
        self.decoding = config.decoding
        if self.decoding == "auto":
            self.decoding = "simcc" if len(outputs) == 2 else "heatmap"
        expected_outputs = 2 if self.decoding == "simcc" else 1
        if len(outputs) < expected_outputs:
            raise ModelFileError(config.pose_model, f"{self.decoding} decoding needs {expected_outputs} output(s), the model has {len(outputs)}")
        n_keypoints = outputs[0].shape[1] if len(outputs[0].shape) >= 2 else None
        if isinstance(n_keypoints, int) and n_keypoints != LAYOUT_SIZES[config.layout]:
            raise ModelFileError(config.pose_model, f"the model predicts {n_keypoints} keypoints, layout {config.layout.value} has {LAYOUT_SIZES[config.layout]}")
        logger.debug("ONNX top-down ready: detector %s, pose %s (%s)", self.detector_size, self.pose_size, self.decoding)

    def person_boxes(self, frame_rgb: np.ndarray) -> np.ndarray:
        """(N, 5) person boxes x0, y0, x1, y1 (frame pixels) and score, best first, after NMS."""
        import cv2

        self._require_open()
        height, width = check_frame(frame_rgb)
        config = self.config
        canvas, scale = letterbox(frame_rgb, *self.detector_size, config.detector_pad_value)
        outputs = self._detector.run(None, {self._det_input: _to_tensor(canvas, config.detector_mean, config.detector_std, config.detector_bgr)})
        boxes, labels = self._parse_detections(outputs)
        keep = (labels == config.person_label) & (boxes[:, 4] >= self.min_detection_confidence)
        boxes = boxes[keep]
        if len(boxes) == 0:
            return np.zeros((0, 5))
        boxes[:, :4] /= scale
        boxes[:, [0, 2]] = boxes[:, [0, 2]].clip(0, width)
        boxes[:, [1, 3]] = boxes[:, [1, 3]].clip(0, height)
        boxes = boxes[(boxes[:, 2] > boxes[:, 0]) & (boxes[:, 3] > boxes[:, 1])]
        xywh = np.column_stack([boxes[:, 0], boxes[:, 1], boxes[:, 2] - boxes[:, 0], boxes[:, 3] - boxes[:, 1]])
        kept = cv2.dnn.NMSBoxes(xywh.tolist(), boxes[:, 4].tolist(), self.min_detection_confidence, config.nms_iou)
        kept = np.asarray(kept, dtype=int).reshape(-1)
        boxes = boxes[kept]
        return boxes[np.argsort(-boxes[:, 4])][: config.max_persons]

    def _parse_detections(self, outputs: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
        """(N, 5) boxes with score and (N,) labels from the detector's outputs."""
        first = np.asarray(outputs[0], dtype=np.float64)
        if first.ndim == 3:
            first = first[0]
        if first.ndim != 2 or first.shape[1] not in (5, 6):
            raise ModelFileError(self.config.detector_model, f"expected detections (1, N, 5|6), got {np.asarray(outputs[0]).shape}")
        if first.shape[1] == 6:
            return first[:, :5].copy(), first[:, 5].astype(int)
        if len(outputs) > 1:
            labels = np.asarray(outputs[1]).reshape(-1).astype(int)
            if len(labels) != len(first):
                raise ModelFileError(self.config.detector_model, f"{len(first)} boxes but {len(labels)} labels")
        else:
            labels = np.full(len(first), self.config.person_label)
        return first.copy(), labels

    def keypoints(self, frame_rgb: np.ndarray, boxes: np.ndarray) -> list[np.ndarray]:
        """Per box, (K, 3) keypoints in frame pixels and confidence, in the model's layout."""
        import cv2

        self._require_open()
        check_frame(frame_rgb)
        config = self.config
        input_w, input_h = self.pose_size
        transforms = [crop_transform(box[:4], input_w, input_h, config.box_padding) for box in boxes]
        crops = [
            _to_tensor(cv2.warpAffine(frame_rgb, m, (input_w, input_h), flags=cv2.INTER_LINEAR, borderValue=(0, 0, 0)), config.pose_mean, config.pose_std, config.pose_bgr)
            for m in transforms
        ]
        if not crops:
            return []
        if self._pose_batch:
            outputs = self._pose.run(None, {self._pose_input: np.concatenate(crops)})  # each (B, K, ...)
            per_crop = [[out[i] for out in outputs] for i in range(len(crops))]
        else:
            per_crop = [[out[0] for out in self._pose.run(None, {self._pose_input: crop})] for crop in crops]
        results = []
        for outputs, m in zip(per_crop, transforms):
            if self.decoding == "simcc":
                points = decode_simcc(np.asarray(outputs[0]), np.asarray(outputs[1]), config.simcc_split_ratio)
            else:
                points = decode_heatmaps(np.asarray(outputs[0]), input_w, input_h)
            if len(points) != LAYOUT_SIZES[config.layout]:
                raise ModelFileError(config.pose_model, f"the model predicted {len(points)} keypoints, layout {config.layout.value} has {LAYOUT_SIZES[config.layout]}")
            inverse = cv2.invertAffineTransform(m)
            points[:, :2] = points[:, :2] @ inverse[:, :2].T + inverse[:, 2]
            results.append(points)
        return results

    def detect(self, frame_rgb: np.ndarray) -> list[Person2D]:
        """Every person the detector finds, with the pose model's keypoints."""
        height, width = check_frame(frame_rgb)
        boxes = self.person_boxes(frame_rgb)
        people = []
        for box, points in zip(boxes, self.keypoints(frame_rgb, boxes)):
            mapped = map_keypoints(points, self.config.layout)
            people.append(
                person_from_points(
                    mapped, width, height, score=float(box[4]), box=tuple(box[:4]), min_keypoint_confidence=self.min_keypoint_confidence
                )
            )
        return people

    def close(self) -> None:
        self._detector = self._pose = None
        super().close()
