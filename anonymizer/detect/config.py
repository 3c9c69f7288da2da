"""Typed settings of each keypoint detector; the keypoints stage config composes them."""

from __future__ import annotations

from enum import Enum
from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

from anonymizer.detect.layouts import Layout


class DetectorKind(str, Enum):
    MEDIAPIPE_MULTIPOSE = "mediapipe-multipose"  # Tasks PoseLandmarker, several people
    MEDIAPIPE_BLAZEPOSE = "mediapipe-blazepose"  # legacy single-person graph
    ONNX_TOPDOWN = "onnx-topdown"  # ONNX person detector + top-down pose model, local files
    IMPORT = "import"  # precomputed keypoints next to each source


class _Frozen(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")


class MediaPipeConfig(_Frozen):
    """MediaPipe Tasks PoseLandmarker in IMAGE mode, with extra passes for people one pass misses.

    BlazePose's person detector sees a 224 x 224 letterbox of its input, so in a whole 640 x 480
    frame it misses most people under about a third of the frame's height, and it suppresses one
    of two overlapping people. Each frame therefore runs, in order, each pass painting out the
    people it found (their skeletons) before the next:

    1. with ``follow_previous``, a square crop around each person found in the previous frame
       (nearest first), so people stay found from frame to frame at a higher magnification;
    2. every ``full_frame_every``-th frame, the whole frame, for people who just came in;
    3. every ``tile_every``-th frame, ``tile_grid`` x ``tile_grid`` overlapping tiles, for small
       people nobody found yet.

    Passes 2 and 3 also run whenever a followed person was not found again, or nobody was
    followed. Each pass costs one run of the person detector (about 13 ms on a 2-core laptop) and
    one run of the landmark model per person it finds (about 20 ms), so the schedule sets the
    speed: following one person with the whole frame every 3rd frame and tiles every 6th costs
    about 1.8 detector runs a frame instead of 2.8. A person who walks in is found within
    ``full_frame_every`` frames, which the tracker's birth threshold waits longer than.

    The detector remembers only the previous frame's boxes, never an identity: linking frames is
    the tracker's job. Call ``reset()`` between clips.
    """

    num_poses: int = Field(6, ge=1, le=32, description="people one pass may return")
    min_presence_confidence: float = Field(0.5, ge=0, le=1, description="pose presence score to keep a pose")
    tile_grid: int = Field(2, ge=1, le=4, description="tiles per side in pass 2; 1 runs the full frame only")
    tile_overlap: float = Field(
        0.5, ge=0, lt=1, description="share of a tile overlapping its neighbour; 0.5 keeps anyone under half a tile whole in some tile"
    )
    tile_every: int = Field(6, ge=1, description="run the tile pass on every n-th frame (and when someone followed is lost)")
    full_frame_every: int = Field(
        3, ge=1, description="run the whole-frame pass on every n-th frame (and when someone followed is lost or nobody is followed)"
    )
    follow_previous: bool = Field(True, description="search a crop around each person of the previous frame first")
    follow_padding: float = Field(1.6, ge=1.0, description="side of a follow crop, as a multiple of the person's larger box side")
    mask_found: bool = Field(True, description="paint out people found by earlier passes before the next")
    duplicate_oks: float = Field(0.5, gt=0, le=1, description="a detection this similar (OKS) to a kept one is a duplicate")


class OnnxTopDownConfig(_Frozen):
    """An ONNX person detector and an ONNX top-down pose model, both local files (never downloaded).

    The person detector takes one (1, 3, H, W) image, letterboxed to its input size and padded with
    ``detector_pad_value``, and returns either ``dets`` (1, N, 5) boxes x0 y0 x1 y1 score with
    optional ``labels`` (1, N) (mmdeploy's end-to-end YOLOX / RTMDet export), or one (1, N, 6) /
    (N, 6) array x0 y0 x1 y1 score label. Boxes are in input pixels; NMS is applied again here.

    The pose model takes one (1, 3, h, w) crop of a person, and returns heatmaps (1, K, h', w')
    (ViTPose, SimpleBaseline) or SimCC vectors (1, K, w * r) and (1, K, h * r) (RTMPose), in
    ``layout`` order.
    """

    detector_model: Path = Field(description="local .onnx person detector")
    pose_model: Path = Field(description="local .onnx top-down pose model")
    detector_input_size: tuple[int, int] | None = Field(None, description="(width, height); default from the model")
    detector_mean: tuple[float, float, float] = (0.0, 0.0, 0.0)
    detector_std: tuple[float, float, float] = (1.0, 1.0, 1.0)
    detector_bgr: bool = Field(True, description="feed the detector BGR (mmdet/YOLOX convention)")
    detector_pad_value: float = 114.0
    person_label: int = Field(0, ge=0, description="class id of a person in the detector's labels")
    nms_iou: float = Field(0.65, gt=0, le=1)
    max_persons: int = Field(20, ge=1)
    pose_input_size: tuple[int, int] | None = Field(None, description="(width, height); default from the model")
    pose_mean: tuple[float, float, float] = (123.675, 116.28, 103.53)
    pose_std: tuple[float, float, float] = (58.395, 57.12, 57.375)
    pose_bgr: bool = Field(False, description="feed the pose model BGR instead of RGB")
    box_padding: float = Field(1.25, ge=1.0, description="the person's box is enlarged by this before cropping")
    decoding: Literal["auto", "heatmap", "simcc"] = Field("auto", description="auto: two outputs are SimCC, one is heatmaps")
    simcc_split_ratio: float = Field(2.0, gt=0)
    layout: Layout = Field(Layout.COCO17, description="the pose model's keypoint order")
    threads: int = Field(2, ge=1, description="onnxruntime intra-op threads")


class ImportConfig(_Frozen):
    """Keypoints computed elsewhere, read from a file beside each source instead of detecting.

    For a source ``clip.mp4`` the file is ``clip.mp4`` + ``suffix`` (``clip.mp4.keypoints.json``);
    OpenPose writes one JSON per frame, so its suffix names a folder (``clip.mp4.openpose``).
    """

    format: Literal["coco", "openpose", "anonymizer"] = "anonymizer"
    suffix: str = Field(".keypoints.json", min_length=1, pattern=r"^[^/\\]+$")
    layout: Layout | None = Field(None, description="COCO only: keypoint layout; default from the keypoint count")
