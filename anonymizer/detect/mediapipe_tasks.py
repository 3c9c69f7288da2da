"""Several people per frame with MediaPipe Tasks' PoseLandmarker, from the models in the wheel.

The mediapipe 0.10.21 wheel ships BlazePose's two models (``pose_detection.tflite`` and
``pose_landmark_full.tflite``) for its legacy single-person graph, but not the ``.task`` bundle
the Tasks API loads, and nothing may be downloaded. A plain zip of the two files fails to load:
the Tasks graph reads each model's input normalisation from TFLite metadata, which these files
lack. :func:`ensure_pose_bundle` adds that metadata with the metadata writer shipped in the same
wheel (the detector takes pixels scaled to [-1, 1], the landmark model to [0, 1], as the legacy
graph feeds them) and zips both under the names the Tasks graph looks for. The bundle is built
once per machine into ``$ANONYMIZER_CACHE_DIR/mediapipe/`` (default ``~/.cache/anonymizer``),
named by a digest of everything it is made from, and written atomically.

:class:`MediaPipePoseDetector` runs the landmarker in IMAGE mode (VIDEO mode's own tracking
merged overlapping people; the project's tracker links frames instead) on several regions of
each frame: crops around the people of the previous frame, the whole frame, and tiles; see
:class:`~anonymizer.detect.config.MediaPipeConfig`. A pose whose landmarks reach a crop's inner
edge may be cut by it, so it is kept only when no other region sees that person whole; repeats
are recognised by OKS, and by a face where a kept person's face is. A follow crop shows only the
followed person's surroundings and takes only a pose closer to theirs than to anyone else's, so
that one person's face is never joined to another's legs (see :meth:`MediaPipePoseDetector._search`).

Three more searches find people those passes miss. A dim frame is brightened for the detector
(:func:`brightened`). Someone followed and lost is searched for where they were going, in a crop
that may reach past the frame's edge (:func:`padded_crop`), for :data:`LOST_SEARCH_FRAMES`
frames. Now and then, and whenever someone is lost, the person segmentation model of the wheel
(:class:`PersonSegmenter`) runs on a grid of tiles, and each person-shaped blob nobody found
covers gets a crop of its own, turned upright as well where the blob lies sideways: small people
far away, and infants lying down.
"""

from __future__ import annotations

import hashlib
import logging
import os
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from anonymizer.core.errors import ModelFileError
from anonymizer.core.records import Person2D
from anonymizer.core.sealing import sealed
from anonymizer.detect.base import DetectorBase, check_frame
from anonymizer.detect.config import MediaPipeConfig
from anonymizer.detect.layouts import Layout, keypoint_box, map_keypoints, person_from_points
from anonymizer.detect.native_output import native_stderr_to_log
from anonymizer.detect.similarity import box_cover, box_iou, face_distance, mirrored, oks

logger = logging.getLogger(__name__)

CACHE_ENV = "ANONYMIZER_CACHE_DIR"
BUNDLE_VERSION = "1"
# Names the Tasks PoseLandmarker graph looks up inside its bundle.
DETECTOR_ENTRY = "pose_detector.tflite"
LANDMARKS_ENTRY = "pose_landmarks_detector.tflite"
# Wheel files and the input normalisation (mean, std over 0-255 pixels) each model was trained with.
WHEEL_MODELS: dict[str, tuple[str, float, float]] = {
    DETECTOR_ENTRY: ("modules/pose_detection/pose_detection.tflite", 127.5, 127.5),
    LANDMARKS_ENTRY: ("modules/pose_landmark/pose_landmark_full.tflite", 0.0, 255.0),
}
# People found by an earlier pass are painted out along their skeleton: limbs this thick and a
# head this wide, as shares of the person's height.
LIMB_WIDTH = 0.09
HEAD_WIDTH = 0.16
# BlazePose landmark pairs drawn as limbs, and the torso's corners (shoulders, hips).
_LIMBS = ((11, 13), (13, 15), (12, 14), (14, 16), (23, 25), (25, 27), (24, 26), (26, 28), (27, 31), (28, 32), (27, 29), (28, 30), (11, 12), (23, 24), (11, 23), (12, 24))
_TORSO = (11, 12, 24, 23)
# A pose whose landmarks come this close (share of the crop) to a crop's inner edge may be cut by it.
EDGE_MARGIN = 0.02
MASK_VALUE = 128
# A pose found in a follow crop is taken for the followed person only when this alike.
FOLLOW_MIN_IOU = 0.4
FOLLOW_MAX_GROWTH = 1.25
# A follow crop shows only the followed person's previous box grown by this share of its height
# on every side (a child walking at 1 m/s, 3 m away, moves about 0.03 heights a frame).
FOLLOW_KEEP_MARGIN = 0.12
# A left-right swapped repeat is a duplicate only in much the same box and when, swapped back,
# it lies on the kept pose almost exactly.
MIRROR_SAME_BOX_IOU = 0.6
MIRROR_MIN_OKS = 0.85
# Frames the whole-frame and tile passes run every frame after someone followed was lost: a child
# crossing behind another at a walk is hidden and coming out again for about half a second.
SEARCH_AFTER_LOSS_FRAMES = 12
# Extra runs over one whole-frame or tile region, each after what the last run found is painted out.
REGION_REPEATS = 2
# A pose lying this much inside a kept person's box, its face within this share of their height of
# theirs, is them again.
GHOST_MIN_COVER = 0.8
SAME_FACE = 0.15
# Landmarks at least this likely to be in frame (presence) span a person's box.
BOX_MIN_PRESENCE = 0.5
# A dim frame (its brightest 1 % of pixels below this share of white) is brightened, for the
# detector only, until they reach it: BlazePose found nobody in anny renders at 15 % of their
# light, and a newborn in an incubator is filmed in such light. The gain is capped so that the
# sensor noise of a nearly black frame is not made into people.
DIM_TARGET = 0.6
DIM_MIN_GAIN = 1.25
DIM_MAX_GAIN = 8.0
# A person lost from the follow crops is searched for where they were going: a square around
# their last box moved on by their last motion, this many frames (they may stand at the frame's
# edge, cut by it, where the whole frame and tiles see only a sliver of them).
LOST_SEARCH_FRAMES = 25
# A lost person whose expected box overlaps someone found this much (IoU) is found again, or is
# the same as one lost before; at most this many are searched for, the latest lost first (each
# costs a run of the person detector a frame).
LOST_FOUND_IOU = 0.3
LOST_MAX = 2
# A pose found where a lost person is expected is taken only at much their size and place: that
# crop magnifies whatever is there, and BlazePose makes people of hands and paper. Someone lying
# this much inside another person's box is not searched for (most such are those ghosts).
LOST_MAX_GROWTH = 1.5
LOST_MIN_IOU = 0.2
LOST_INSIDE_COVER = 0.8
# Person segmentation (the selfie segmentation model in the wheel) places crops on person-shaped
# blobs no one found covers: small people far away and people lying down, whom BlazePose's person
# detector, trained on upright people large in its 224 x 224 input, misses. A blob counts from
# this many pixels and this probability; its crop is this many times its larger side, at least
# this many pixels; at most this many crops a frame.
SEGMENT_MIN_PROBABILITY = 0.5
SEGMENT_MIN_PIXELS = 40
SEGMENT_CROP_SCALE = 2.2
SEGMENT_MIN_CROP = 64
SEGMENT_MAX_CROPS = 4
# The segmentation runs on this many tiles a side (more than the landmarker's: the model sees
# 256 x 256, and a person a fifth of the frame high is a few pixels wide in a whole-frame view).
SEGMENT_GRID = 3
SEGMENT_OVERLAP = 0.25
# The segmentation runs on the first frame, on the frame someone followed is lost, and every this
# many frames (its 9 tiles cost about 45 ms of one core, about 2 ms a frame spread over 24; a person
# it finds is followed from then on).
SEGMENT_EVERY = 24
# A blob this much inside a found person's box (grown by the share of its height) is that person.
SEGMENT_EXPLAINED_COVER = 0.5
SEGMENT_EXPLAINED_MARGIN = 0.1


def cache_root() -> Path:
    """``$ANONYMIZER_CACHE_DIR``, default ``~/.cache/anonymizer``."""
    root = os.environ.get(CACHE_ENV)
    return Path(root) if root else Path.home() / ".cache" / "anonymizer"


def _wheel_dir() -> Path:
    try:
        import mediapipe
    except ImportError as exc:
        raise ModelFileError("mediapipe", f"mediapipe cannot be imported ({exc})") from exc
    return Path(mediapipe.__file__).parent


def _bundle_name(wheel: Path) -> str:
    import mediapipe

    digest = hashlib.sha256(f"bundle {BUNDLE_VERSION} mediapipe {mediapipe.__version__}\n".encode())
    for entry, (relative, mean, std) in sorted(WHEEL_MODELS.items()):
        path = wheel / relative
        if not path.is_file():
            raise ModelFileError(path, "BlazePose model missing from the mediapipe wheel")
        digest.update(f"{entry} {mean} {std} {path.stat().st_size}\n".encode())
        digest.update(hashlib.sha256(path.read_bytes()).digest())
    return f"pose_landmarker-{digest.hexdigest()[:16]}.task"


def _with_metadata(model: bytes, name: str, mean: float, std: float) -> bytes:
    from mediapipe.tasks.python.metadata.metadata_writers import metadata_writer

    writer = metadata_writer.MetadataWriter.create(bytearray(model))
    writer.add_general_info(name, "BlazePose model from the mediapipe wheel, with input normalisation metadata")
    writer.add_image_input(norm_mean=[mean], norm_std=[std])
    with_metadata, _ = writer.populate()
    return bytes(with_metadata)


def _bundle_is_whole(path: Path) -> bool:
    try:
        with zipfile.ZipFile(path) as bundle:
            return sorted(bundle.namelist()) == sorted(WHEEL_MODELS) and bundle.testzip() is None
    except (OSError, zipfile.BadZipFile):
        return False


def ensure_pose_bundle(cache_dir: Path | None = None) -> Path:
    """Path of the PoseLandmarker bundle built from the installed wheel; builds it if missing.

    Args:
        cache_dir: folder for the bundle; default ``cache_root() / "mediapipe"``.
    Raises:
        ModelFileError: mediapipe or its models are missing, or the bundle cannot be written.
    """
    wheel = _wheel_dir()
    folder = Path(cache_dir) if cache_dir is not None else cache_root() / "mediapipe"
    path = folder / _bundle_name(wheel)
    if path.is_file() and _bundle_is_whole(path):
        return path
    from mediapipe.tasks.python.metadata.metadata_writers import model_asset_bundle_utils

    logger.info("building the MediaPipe PoseLandmarker bundle from the installed wheel into %s", folder)
    models = {
        entry: _with_metadata((wheel / relative).read_bytes(), Path(entry).stem, mean, std)
        for entry, (relative, mean, std) in WHEEL_MODELS.items()
    }
    try:
        # Several workers may build at once: each writes its own file and renames it into place.
        with sealed(path, unique=True) as staging:
            model_asset_bundle_utils.create_model_asset_bundle(models, str(staging))
    except OSError as exc:
        raise ModelFileError(path, f"cannot write the PoseLandmarker bundle ({exc.strerror or exc})") from exc
    return path


@dataclass
class _Candidate:
    points: np.ndarray  # (23, 3) frame pixels, confidence
    box: tuple[float, float, float, float]
    score: float
    on_tile_edge: bool  # reaches the inner edge of the crop it was found in
    velocity: tuple[float, float] = (0.0, 0.0)  # box centre's motion since the previous frame, pixels


@dataclass
class _Lost:
    person: _Candidate  # as last found
    frames: int = 0  # since then


def _grown(box, margin: float) -> tuple[float, float, float, float]:
    grow = margin * max(box[3] - box[1], 1.0)
    return (box[0] - grow, box[1] - grow, box[2] + grow, box[3] + grow)


def _centre(box) -> np.ndarray:
    return np.array([(box[0] + box[2]) / 2, (box[1] + box[3]) / 2])


class PersonSegmenter:
    """Person probability per pixel, with the selfie segmentation model in the mediapipe wheel
    (its general 256 x 256 model; the legacy graph, as nothing else loads it without a download).

    Raises:
        ModelFileError: the model is missing or MediaPipe cannot load it.
    """

    MODEL = "modules/selfie_segmentation/selfie_segmentation.tflite"

    def __init__(self):
        path = _wheel_dir() / self.MODEL
        if not path.is_file():
            raise ModelFileError(path, "person segmentation model missing from the mediapipe wheel")
        from mediapipe.python.solutions import selfie_segmentation

        try:
            with native_stderr_to_log(logger):
                self._graph = selfie_segmentation.SelfieSegmentation(model_selection=0)
        except (RuntimeError, ValueError, OSError) as exc:
            raise ModelFileError(path, f"MediaPipe cannot load the person segmentation model ({exc})") from exc
        self._started = False

    def probability(self, image: np.ndarray) -> np.ndarray:
        """(H, W) float32 0-1: how likely each pixel of ``image`` ((H, W, 3) uint8 RGB) shows a person."""
        if image.shape[0] == 0 or image.shape[1] == 0:
            # MediaPipe aborts the whole process on an empty image (a tile of a 1-pixel video).
            return np.zeros(image.shape[:2], np.float32)
        if self._started:
            return self._graph.process(np.ascontiguousarray(image)).segmentation_mask
        with native_stderr_to_log(logger):  # the graph starts, and logs natively, on the first image
            mask = self._graph.process(np.ascontiguousarray(image)).segmentation_mask
        self._started = True
        return mask

    def close(self) -> None:
        if self._graph is not None:
            self._graph.close()
            self._graph = None


def _like(box, previous, min_iou: float = FOLLOW_MIN_IOU, max_growth: float = FOLLOW_MAX_GROWTH) -> bool:
    """Whether ``box`` could be the person of ``previous`` one frame on."""
    growth = (box[3] - box[1]) / max(previous[3] - previous[1], 1.0)
    iou = box_iou(np.array([box]), np.array([previous]))[0, 0]
    return bool(iou >= min_iou and 1 / max_growth <= growth <= max_growth)


def _keep_only(image: np.ndarray, box, origin: tuple[int, int], margin: float) -> np.ndarray:
    """A copy of ``image`` (a crop whose top-left corner is ``origin`` in frame pixels) painted
    :data:`MASK_VALUE` outside ``box`` (frame pixels) grown by ``margin`` of its height."""
    grow = margin * max(box[3] - box[1], 1.0)
    ox, oy = origin
    x0, y0 = max(int(np.floor(box[0] - grow)) - ox, 0), max(int(np.floor(box[1] - grow)) - oy, 0)
    x1, y1 = max(int(np.ceil(box[2] + grow)) - ox, 0), max(int(np.ceil(box[3] + grow)) - oy, 0)
    out = np.full_like(image, MASK_VALUE)
    out[y0:y1, x0:x1] = image[y0:y1, x0:x1]
    return out


def brightened(frame_rgb: np.ndarray) -> np.ndarray:
    """``frame_rgb`` with a gain that lifts its brightest 1 % of pixels to :data:`DIM_TARGET`, when
    that is at least :data:`DIM_MIN_GAIN` (a dim frame); the frame itself otherwise."""
    luma = frame_rgb[::4, ::4].mean(axis=2)  # every 16th pixel is plenty for a percentile
    gain = min(DIM_TARGET * 255.0 / max(float(np.percentile(luma, 99)), 1.0), DIM_MAX_GAIN)
    if gain < DIM_MIN_GAIN:
        return frame_rgb
    lut = np.clip(np.arange(256) * gain, 0, 255).astype(np.uint8)
    return lut[frame_rgb]


def square_region(box, padding: float, min_side: float = 0.0) -> tuple[int, int, int, int]:
    """Square region (x0, y0, x1, y1 pixels) centred on a box, its larger side times ``padding``
    (at least ``min_side``); it may reach beyond the frame, where :func:`padded_crop` fills it."""
    side = max(max(box[2] - box[0], box[3] - box[1]) * padding, min_side)
    cx, cy = (box[0] + box[2]) / 2, (box[1] + box[3]) / 2
    return (int(round(cx - side / 2)), int(round(cy - side / 2)), int(round(cx + side / 2)), int(round(cy + side / 2)))


def padded_crop(image: np.ndarray, region: tuple[int, int, int, int]) -> np.ndarray:
    """``image[y0:y1, x0:x1]``, filled with :data:`MASK_VALUE` where the region leaves the image.

    A person cut by the frame's edge is found in a crop that goes on past it: BlazePose found a
    toddler standing at the edge of a real clip in such a crop, and not in any crop ending there.
    """
    height, width = image.shape[:2]
    x0, y0, x1, y1 = region
    if x0 >= 0 and y0 >= 0 and x1 <= width and y1 <= height:
        return image[y0:y1, x0:x1]
    out = np.full((y1 - y0, x1 - x0, 3), MASK_VALUE, image.dtype)
    ix0, iy0, ix1, iy1 = max(x0, 0), max(y0, 0), min(x1, width), min(y1, height)
    if ix0 < ix1 and iy0 < iy1:
        out[iy0 - y0 : iy1 - y0, ix0 - x0 : ix1 - x0] = image[iy0:iy1, ix0:ix1]
    return out


def follow_region(box, width: int, height: int, padding: float) -> tuple[int, int, int, int]:
    """Square region (x0, y0, x1, y1 pixels) around a box, its larger side times ``padding``,
    shifted inside the frame where it can be; the landmarker letterboxes to a square, so a square
    crop magnifies the person most."""
    side = min(max(box[2] - box[0], box[3] - box[1]) * padding, width, height)
    cx = min(max((box[0] + box[2]) / 2, side / 2), width - side / 2)
    cy = min(max((box[1] + box[3]) / 2, side / 2), height - side / 2)
    return (int(round(cx - side / 2)), int(round(cy - side / 2)), int(round(cx + side / 2)), int(round(cy + side / 2)))


def tile_regions(width: int, height: int, grid: int, overlap: float) -> list[tuple[int, int, int, int]]:
    """``grid`` x ``grid`` tiles (x0, y0, x1, y1 pixels) covering the frame, neighbours sharing ``overlap``."""
    if grid <= 1:
        return []
    tile_w = width / (grid - (grid - 1) * overlap)
    tile_h = height / (grid - (grid - 1) * overlap)
    regions = []
    for row in range(grid):
        for col in range(grid):
            x0, y0 = col * tile_w * (1 - overlap), row * tile_h * (1 - overlap)
            regions.append((int(round(x0)), int(round(y0)), int(round(min(width, x0 + tile_w))), int(round(min(height, y0 + tile_h)))))
    return regions


class MediaPipePoseDetector(DetectorBase):
    """Every person in a frame, with MediaPipe Tasks PoseLandmarker (IMAGE mode).

    Args:
        config: passes and thresholds.
        min_detection_confidence: the person detector's score threshold.
        min_keypoint_confidence: keypoint confidences (landmark visibility) below this become 0.
        cache_dir: where the bundle is built; see :func:`ensure_pose_bundle`.
    Raises:
        ModelFileError: mediapipe, its models or the bundle are unusable.
    """

    def __init__(
        self,
        config: MediaPipeConfig | None = None,
        *,
        min_detection_confidence: float = 0.5,
        min_keypoint_confidence: float = 0.0,
        cache_dir: Path | None = None,
    ):
        self.config = config or MediaPipeConfig()
        self.min_keypoint_confidence = min_keypoint_confidence
        self.bundle_path = ensure_pose_bundle(cache_dir)
        import mediapipe
        from mediapipe.tasks.python import BaseOptions, vision

        self._mp = mediapipe
        options = vision.PoseLandmarkerOptions(
            base_options=BaseOptions(model_asset_path=str(self.bundle_path)),
            running_mode=vision.RunningMode.IMAGE,
            num_poses=self.config.num_poses,
            min_pose_detection_confidence=min_detection_confidence,
            min_pose_presence_confidence=self.config.min_presence_confidence,
            output_segmentation_masks=False,
        )
        try:
            with native_stderr_to_log(logger):
                self._landmarker = vision.PoseLandmarker.create_from_options(options)
        except (RuntimeError, ValueError, OSError) as exc:
            raise ModelFileError(self.bundle_path, f"MediaPipe cannot load the PoseLandmarker bundle ({exc})") from exc
        self._graph_started = False
        self._segmenter = PersonSegmenter()
        self.reset()
        logger.debug("PoseLandmarker ready from %s", self.bundle_path)

    def _poses(self, image: np.ndarray) -> list[np.ndarray]:
        """Each pose found: (33, 4) landmarks (x, y normalised to ``image``, visibility, presence)."""
        frame = self._mp.Image(image_format=self._mp.ImageFormat.SRGB, data=np.ascontiguousarray(image))
        if self._graph_started:
            result = self._landmarker.detect(frame)
        else:  # the graph's calculators start, and log natively, on the first image
            with native_stderr_to_log(logger):
                result = self._landmarker.detect(frame)
            self._graph_started = True
        return [np.array([(lm.x, lm.y, lm.visibility or 0.0, lm.presence or 0.0) for lm in pose]) for pose in result.pose_landmarks]

    def reset(self) -> None:
        """Forget the previous frame (call between clips)."""
        self._previous: list[_Candidate] = []
        self._calls = 0
        self._searching = 0  # frames left of searching the whole frame and the tiles every frame
        self._lost: list[_Lost] = []  # people followed and not found again, searched where they were going

    def detect(self, frame_rgb: np.ndarray) -> list[Person2D]:
        """Every person found in one frame (frames of a clip in order; see :class:`MediaPipeConfig`).

        Args:
            frame_rgb: (H, W, 3) uint8 RGB.
        Returns:
            Boxes and keypoints in pixels of ``frame_rgb``; confidence = landmark visibility.
        """
        self._require_open()
        height, width = check_frame(frame_rgb)
        config = self.config
        kept: list[_Candidate] = []
        held: list[_Candidate] = []  # cut by a crop's edge: kept only if no other region saw them whole
        seen = brightened(frame_rgb)  # what every pass sees; people are painted out of ``work`` only
        work = np.array(seen, copy=True) if config.mask_found else seen
        followed = sorted(self._previous, key=lambda c: -c.box[3]) if config.follow_previous else []
        for person in followed:  # nearest (lowest in the frame) first, so it is painted out first
            self._search(work, follow_region(person.box, width, height, config.follow_padding), kept, held, crop=True, follow=person)
        found_again = {id(self._closest_previous(c)) for c in kept + held} if followed else set()
        newly_lost = [p for p in followed if id(p) not in found_again]
        if newly_lost:
            # Someone followed was not found again: occluded, often by whoever they cross. They
            # come out beside the person in front, too close and too small for the whole frame
            # pass to see them, so the tiles look too, every frame for a while.
            self._searching = SEARCH_AFTER_LOSS_FRAMES
        remembered = self._remember_lost(newly_lost, width, height)
        for missing in self._lost:
            missing.frames += 1
            expected = self._expected_box(missing, width, height)
            self._search(work, square_region(expected, config.follow_padding), kept, held, crop=True, near=expected)
        lost = self._searching > 0
        self._searching = max(self._searching - 1, 0)
        # The tile pass is offset from the whole-frame pass so that their costs fall on different frames.
        tiles_due = lost or self._calls == 0 or self._calls % config.tile_every == config.tile_every // 2
        if lost or tiles_due or not followed or self._calls % config.full_frame_every == 0:
            self._search_until_done(work, (0, 0, width, height), kept, held, crop=False)
        if tiles_due:
            for region in tile_regions(width, height, config.tile_grid, config.tile_overlap):
                self._search_until_done(work, region, kept, held, crop=True)
        segment_due = self._calls == 0 or self._calls % SEGMENT_EVERY == SEGMENT_EVERY // 2 + 1 or remembered
        if config.tile_grid > 1 and segment_due:
            # Part of the search for small people, so ``tile_grid = 1`` (the whole frame only) runs
            # without it; on a light frame of the default schedule: no tiles, and no whole frame
            # where someone is followed.
            self._search_segments(seen, work, tile_regions(width, height, SEGMENT_GRID, SEGMENT_OVERLAP), kept, held)
        for candidate in sorted(held, key=lambda c: -c.score):
            if not self._duplicate(candidate, kept):
                kept.append(candidate)
        if self._previous:
            for candidate in kept:
                previous = self._closest_previous(candidate)
                if _like(candidate.box, previous.box):
                    candidate.velocity = tuple(map(float, _centre(candidate.box) - _centre(previous.box)))
        self._lost = [lost for lost in self._lost if not self._found_again(lost, kept, width, height)]
        self._previous = list(kept)
        self._calls += 1
        return [
            Person2D(box=c.box, score=c.score, keypoints=[tuple(map(float, p)) for p in c.points])
            for c in kept
        ]

    def _remember_lost(self, newly_lost: list[_Candidate], width: int, height: int) -> int:
        """Add people just lost to those searched for, dropping those searched for long enough and
        older entries of the same place; returns how many were added."""
        remembered = [lost for lost in self._lost if lost.frames < LOST_SEARCH_FRAMES]
        others = np.array([p.box for p in self._previous])
        added = 0
        for person in sorted(newly_lost, key=lambda p: p.score):
            inside = box_cover(np.array([person.box]), others)[0]
            inside[[q is person for q in self._previous]] = 0.0
            if (inside >= LOST_INSIDE_COVER).any():
                continue
            added += 1
            if remembered:
                expected = np.array([self._expected_box(lost, width, height) for lost in remembered])
                same = box_iou(np.array([person.box]), expected)[0] >= LOST_FOUND_IOU
                remembered = [lost for lost, drop in zip(remembered, same) if not drop]
            remembered.append(_Lost(person))
        self._lost = remembered[-LOST_MAX:]
        return added

    @staticmethod
    def _expected_box(lost: _Lost, width: int, height: int) -> tuple[float, float, float, float]:
        """Where a lost person would be now, going on as they went, their centre kept in the frame."""
        box = np.array(lost.person.box, dtype=np.float64)
        shift = np.array(lost.person.velocity) * lost.frames
        centre = np.clip(_centre(box) + shift, (0.0, 0.0), (float(width), float(height)))
        moved = box + np.tile(centre - _centre(box), 2)
        return tuple(map(float, moved))

    def _found_again(self, lost: _Lost, kept: list[_Candidate], width: int, height: int) -> bool:
        if not kept:
            return False
        expected = np.array([self._expected_box(lost, width, height)])
        return bool((box_iou(expected, np.array([k.box for k in kept]))[0] >= LOST_FOUND_IOU).any())

    def _search_segments(self, seen: np.ndarray, work: np.ndarray, regions, kept: list[_Candidate], held: list[_Candidate]) -> None:
        """Search a square crop around each person-shaped blob that nobody found covers.

        The segmentation runs on ``regions`` (tiles) of the frame as seen, people not painted
        out, so that a small person is magnified; blobs come
        from the frame-wide maximum, so one person cut by two tiles is one blob. A blob wider
        than tall (someone lying) whose crop finds no one is searched again turned upright.
        """
        import cv2

        height, width = seen.shape[:2]
        probability = np.zeros((height, width), np.float32)
        for x0, y0, x1, y1 in regions:
            np.maximum(probability[y0:y1, x0:x1], self._segmenter.probability(seen[y0:y1, x0:x1]), out=probability[y0:y1, x0:x1])
        count, _, stats, _ = cv2.connectedComponentsWithStats((probability >= SEGMENT_MIN_PROBABILITY).astype(np.uint8))
        blobs = [(float(x), float(y), float(x + w), float(y + h)) for x, y, w, h, area in stats[1:count] if area >= SEGMENT_MIN_PIXELS]
        blobs.sort(key=lambda b: -(b[2] - b[0]) * (b[3] - b[1]))
        searched = 0
        for blob in blobs:
            if searched == SEGMENT_MAX_CROPS:
                break
            found = kept + held
            if found:
                grown = np.array([_grown(c.box, SEGMENT_EXPLAINED_MARGIN) for c in found])
                if (box_cover(np.array([blob]), grown)[0] >= SEGMENT_EXPLAINED_COVER).any():
                    continue
            searched += 1
            region = square_region(blob, SEGMENT_CROP_SCALE, SEGMENT_MIN_CROP)
            before = len(kept) + len(held)
            self._search(work, region, kept, held, crop=True, covering=blob)
            if len(kept) + len(held) == before and blob[2] - blob[0] > blob[3] - blob[1]:
                self._search(work, region, kept, held, crop=True, upright=True, covering=blob)

    def _search_until_done(self, work: np.ndarray, region: tuple[int, int, int, int], kept: list[_Candidate], held: list[_Candidate], crop: bool) -> None:
        """:meth:`_search` one region again while it finds someone new (and paints them out).

        BlazePose's person detector keeps one of two people whose boxes overlap much, so a child
        standing in front of an adult hides the adult from the pass that finds the child; with
        the child painted out, the next pass over the same region finds the adult.
        """
        for _ in range(1 + REGION_REPEATS):
            before = [id(k) for k in kept]
            self._search(work, region, kept, held, crop=crop)
            if not self.config.mask_found or [id(k) for k in kept] == before:
                return

    def _search(
        self,
        work: np.ndarray,
        region: tuple[int, int, int, int],
        kept: list[_Candidate],
        held: list[_Candidate],
        crop: bool,
        follow: _Candidate | None = None,
        upright: bool = False,
        near: tuple[float, float, float, float] | None = None,
        covering: tuple[float, float, float, float] | None = None,
    ) -> None:
        """Run the landmarker on one region of ``work``; keep new people and paint them out.

        With ``follow`` (a person of the previous frame), the crop shows only that person's
        previous box grown by :data:`FOLLOW_KEEP_MARGIN`, and only a pose like that person is
        taken: overlapping its box by :data:`FOLLOW_MIN_IOU`, with a height within
        :data:`FOLLOW_MAX_GROWTH`, and closer (OKS) to its previous pose than to anyone else's.
        A follow crop also holds whoever stands near, and BlazePose, which finds a person by the
        face, then joins the face and upper body of someone behind to the followed person's legs;
        hiding what lies beyond the box hides that face where it stands higher, and the pose test
        drops such a pose where it does not. The other passes find the neighbours.

        The region may reach beyond the frame (filled grey, :func:`padded_crop`). With
        ``upright``, the landmarker sees the crop turned a quarter clockwise, so that a body lying
        along it stands. With ``near`` (where a lost person is expected), only a pose of much that
        box's size and place is taken (:data:`LOST_MAX_GROWTH`, :data:`LOST_MIN_IOU`); with
        ``covering`` (a person-shaped blob), only a pose whose box holds most of it.
        """
        import cv2

        height, width = work.shape[:2]
        x0, y0, x1, y1 = region
        if x1 - x0 < 2 or y1 - y0 < 2:
            return
        image = padded_crop(work, region)
        if follow is not None:
            image = _keep_only(image, follow.box, (x0, y0), FOLLOW_KEEP_MARGIN)
        if upright:
            image = cv2.rotate(image, cv2.ROTATE_90_CLOCKWISE)
        for landmarks in self._poses(image):
            if upright:  # (u, v) of the turned crop is (1 - y, x) of the crop
                landmarks = np.column_stack([landmarks[:, 1], 1.0 - landmarks[:, 0], landmarks[:, 2:]])
            xy = np.column_stack([landmarks[:, 0] * (x1 - x0) + x0, landmarks[:, 1] * (y1 - y0) + y0])
            # The box spans every landmark likely in frame, seen or occluded: visibility is often
            # low on a child's legs seen side on, and a box of the upper body alone would not
            # overlap the person's box in the next frame the same way.
            box = keypoint_box(np.column_stack([xy, landmarks[:, 3]]), width, height, BOX_MIN_PRESENCE)
            points = map_keypoints(np.column_stack([xy, landmarks[:, 2]]), Layout.BLAZEPOSE33)
            person = person_from_points(points, width, height, box=box, min_keypoint_confidence=self.min_keypoint_confidence)
            candidate = _Candidate(np.asarray(person.keypoints), person.box, person.score, False)
            if follow is not None and not (_like(person.box, follow.box) and self._closest_previous(candidate) is follow):
                continue
            if near is not None and not _like(person.box, near, LOST_MIN_IOU, LOST_MAX_GROWTH):
                continue
            if covering is not None and box_cover(np.array([covering]), np.array([_grown(person.box, SEGMENT_EXPLAINED_MARGIN)]))[0, 0] < SEGMENT_EXPLAINED_COVER:
                continue
            if crop:
                # Every landmark counts here, even those predicted beyond the crop: a person the
                # crop cuts has landmarks past its edge, however unsure.
                extent = (xy[:, 0].min(), xy[:, 1].min(), xy[:, 0].max(), xy[:, 1].max())
                candidate.on_tile_edge = self._touches_inner_edge(extent, region, width, height)
            if self._duplicate(candidate, kept):
                continue
            if candidate.on_tile_edge:
                held.append(candidate)
                continue
            kept.append(candidate)
            if self.config.mask_found:
                self._paint_out(work, xy, box)

    def _closest_previous(self, candidate: _Candidate) -> _Candidate:
        """The person of the previous frame whose pose is closest (OKS) to ``candidate``'s."""
        area = np.array([(p.box[2] - p.box[0]) * (p.box[3] - p.box[1]) for p in self._previous])
        similarity = oks(np.stack([p.points for p in self._previous]), candidate.points[None], area)[:, 0]
        return self._previous[int(np.argmax(similarity))]

    def _duplicate(self, candidate: _Candidate, kept: list[_Candidate]) -> bool:
        """Whether ``candidate`` is a person already kept; a better-scored repeat replaces it."""
        if not kept:
            return False
        area = np.array([(k.box[2] - k.box[0]) * (k.box[3] - k.box[1]) for k in kept])
        points = np.stack([k.points for k in kept])
        similarity = oks(points, candidate.points[None], area)[:, 0]
        # A later pass over a painted-out person sometimes reports them again with left and right
        # swapped, in much the same box: the same person, whose plain OKS is low. Two people
        # crossing overlap less, and one mirrored does not lie on the other point for point.
        same_box = box_iou(np.array([candidate.box]), np.array([k.box for k in kept]))[0] >= MIRROR_SAME_BOX_IOU
        mirror = oks(points, mirrored(candidate.points)[None], area)[:, 0]
        similarity = np.where(same_box & (mirror >= MIRROR_MIN_OKS), np.maximum(similarity, mirror), similarity)
        # It also reports them again as a ghost inside their painted-out skeleton: a pose lying
        # within the kept person's box, with its face on theirs (a ghost never replaces them).
        # Someone else standing there (a child in front of an adult) shows a face of their own.
        within = box_cover(np.array([candidate.box]), np.array([k.box for k in kept]))[0] >= GHOST_MIN_COVER
        same_face = np.array([face_distance(candidate.points, k.points) <= SAME_FACE * max(k.box[3] - k.box[1], 1.0) for k in kept])
        if (within & same_face).any():
            return True
        best = int(np.argmax(similarity))
        if similarity[best] < self.config.duplicate_oks:
            return False
        if candidate.score > kept[best].score and not candidate.on_tile_edge:
            kept[best] = candidate
        return True

    @staticmethod
    def _touches_inner_edge(box, region, width: int, height: int) -> bool:
        x0, y0, x1, y1 = region
        margin_x, margin_y = EDGE_MARGIN * (x1 - x0), EDGE_MARGIN * (y1 - y0)
        return bool(
            (x0 > 0 and box[0] <= x0 + margin_x)
            or (y0 > 0 and box[1] <= y0 + margin_y)
            or (x1 < width and box[2] >= x1 - margin_x)
            or (y1 < height and box[3] >= y1 - margin_y)
        )

    @staticmethod
    def _paint_out(image: np.ndarray, xy: np.ndarray, box) -> None:
        """Paint a found person's skeleton (limbs, torso, head) flat grey in ``image``, in place.

        Neither its box nor its segmentation: both would also hide whoever stands just in front
        or behind (BlazePose's segmentation is of people, not of this person), and an occluded
        child beside the one found is exactly who the next pass must still see.
        """
        import cv2

        height = max(box[3] - box[1], 1.0)
        points = np.round(xy).astype(np.int32)  # (33, 2) frame pixels
        limb = max(2, int(LIMB_WIDTH * height))
        for a, b in _LIMBS:
            cv2.line(image, tuple(map(int, points[a])), tuple(map(int, points[b])), (MASK_VALUE,) * 3, limb)
        cv2.fillConvexPoly(image, points[list(_TORSO)], (MASK_VALUE,) * 3)
        head = points[:11].mean(0)
        cv2.circle(image, tuple(map(int, head)), max(2, int(HEAD_WIDTH * height / 2)), (MASK_VALUE,) * 3, -1)

    def close(self) -> None:
        landmarker = getattr(self, "_landmarker", None)
        if landmarker is not None:
            landmarker.close()
            self._landmarker = None
        segmenter = getattr(self, "_segmenter", None)
        if segmenter is not None:
            segmenter.close()
            self._segmenter = None
        super().close()
