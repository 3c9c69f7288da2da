"""Which tracks are people: body support, tracks on someone else's head, and duplicate tracks.

The online tracker and the fragment merger link whatever the detector returns. On real footage
that includes things no one should fit: a pose squeezed into a face-sized box on a mother's
head, a lone arm, a pose with its legs in the air drawn over a kneeling boy, and a second track
on one person at the same time. After association and merging, every track is judged on its
observations (each reduced to a few numbers while tracking, see
:class:`~anonymizer.track.observation.Observation`):

* **body support**: an observation is supported when its torso (a shoulder and a hip, or both
  shoulders and the face) and at least one limb (elbow and wrist, or knee and ankle, of one side) are confident *and inside
  its box* (a box is clipped to the frame, so points guessed beyond the frame edge do not
  count; :data:`INSIDE_SLACK` of slack, as the detector's box and its confidences disagree by
  a few pixels at the frame's edge), its head is a head (see *anatomy*), and it is not upside
  down (see *orientation*). A track is a person only with at least ``min_track_frames``
  supported observations (or every frame of a shorter clip: a still image has one) that make
  at least :data:`MIN_SUPPORTED_SHARE` of its observations;
* **anatomy**: a body's face spans a head and sits a neck away from its shoulders, whoever it
  is and however it lies or turns. Seen in profile, the face points close up (down to 0.065
  of the body's size); a bowed head or a crossing brings them near the shoulders (down to
  0.12); never both at once. A pose whose face points lie within :data:`HEAD_MIN_EXTENT` of
  its body's size of each other *and* within :data:`HEAD_MIN_OFFSET` of its shoulders has no
  head: BlazePose found a body in a thing (a baseball glove made a 64 px "person" whose face
  was a dot on its shoulders). Such an observation shows no body;
* **orientation**: an observation is *inverted* when its torso points down (shoulders below the
  hips) and its legs up or its face below the hips, *upright* when its torso points up and its
  legs do not, and of no orientation when it lies sideways or shows too little. A track
  inverted in at least :data:`INVERTED_MIN_SHARE` of its observations, and more often than
  upright, is upside down for real (a handstand, an infant held head down): its inverted
  observations count as supported, unless it lies over a person standing upright, at much
  their height, in most frames they share (:data:`INVERTED_MIN_OVERLAP`,
  :data:`INVERTED_MAX_SIZE_RATIO`): then it is the detector's upside-down copy of them (the kneeling boy's pose "with its legs in the air") and is rejected. In any other
  track an inverted observation is a flip of the detector's and is never fitted (the tracker
  flags it);
* **on another's head**: a track whose box lies inside another's, at most
  :data:`HEAD_MAX_HEIGHT_RATIO` of its height, around its face, in most frames they share, is a
  face-sized phantom, not a person;
* **duplicates**: two tracks whose boxes overlap by :data:`DUPLICATE_MIN_IOU`, or one lying
  :data:`DUPLICATE_MIN_COVER` inside the other (a ghost of someone's upper body), with their
  faces together in most frames they share are one person. The track with fewer supported
  observations is absorbed: its observations where the other has none continue the other (a
  fragment merged), the rest are dropped.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import Enum
from typing import Sequence

import numpy as np

from anonymizer.detect.similarity import box_cover, box_iou
from anonymizer.track.observation import Observation, Orientation

# Share of a track's observations that must show a body (the rest may be occluded views).
MIN_SUPPORTED_SHARE = 0.25
# A keypoint this share of its box's larger side beyond the box still lies inside it: the
# detector spans its box by how likely each landmark is in the frame and reports how likely it
# is seen, and at the frame's edge the two disagree (a real baby's raised arm: its elbow seen
# 4 px beyond a 319 px box). A point guessed beyond the frame lies further out (a lone arm at
# the edge: its hip 0.07 of the box beyond it).
INSIDE_SLACK = 0.03
# No head (see the module docstring): the face points' spread at most this share of the body's
# size (the torso's length or the shoulders' width, the larger) ...
HEAD_MIN_EXTENT = 0.11
# ... and their mean at most this share of it from the shoulders' midpoint. Measured on 697
# detections of real and rendered people (the tracking benchmark's scenes, the dev set's):
# spreads from 0.065 (in profile, 0.39 from the shoulders), offsets from 0.12 (a face turned
# to the camera, spread 0.47), never both under 0.13 and 0.22 (nearest: 0.093 and 0.23, a
# mother bending down); the glove 0.092 and 0.117. The limits lie between, each about a fifth
# from both.
HEAD_MIN_OFFSET = 0.19
# A track on another's head: its box this much inside the other's ...
HEAD_MIN_COVER = 0.7
# ... at most this share of the other's height (a face is about a seventh of a body, a small
# child in front of an adult more than half) ...
HEAD_MAX_HEIGHT_RATIO = 0.4
# ... its centre within this share of the other's height of the other's face ...
HEAD_MAX_FACE_DISTANCE = 0.25
# ... in this share of the frames they share, which must be this share of its own frames.
HEAD_MIN_FRAMES_SHARE = 0.5
# Two tracks overlapping this much with faces together (within this share of the taller box's
# height, less than a head's width: two children cheek to cheek are about 0.12 apart) are one
# person ...
DUPLICATE_MIN_IOU = 0.5
DUPLICATE_FACES_APART = 0.07
# ... or with faces together and the smaller box this much inside the other ...
DUPLICATE_MIN_COVER = 0.6
# ... or, where either face is unknown, overlapping this much.
DUPLICATE_MIN_IOU_FACELESS = 0.7
# ... in this share of the frames they share.
DUPLICATE_MIN_FRAMES_SHARE = 0.6
# A torso pointing further from the horizontal than this (sine of its angle) has an orientation;
# a lying person's (near horizontal) has none.
ORIENTATION_MIN_TILT = 0.5
# Legs or face this far (share of the torso's length) beyond the hips turn the torso's cue into
# a body's: bending over to touch one's toes puts the shoulders below the hips, not the legs above.
ORIENTATION_MARGIN = 0.3
# A track inverted in this share of its observations (and more often than upright) is upside down.
INVERTED_MIN_SHARE = 0.5
# An upside-down track whose box overlaps an upright person's this much (IoU, or the share of
# either box inside the other), in this share of the frames they share, is a copy of them ...
INVERTED_MIN_OVERLAP = 0.3
INVERTED_MIN_FRAMES_SHARE = 0.5
# ... when their boxes are of much one height: an infant held head down against an adult's chest
# lies inside the adult's box too, at well under half the adult's height.
INVERTED_MAX_SIZE_RATIO = 1.6

_SHOULDERS, _HIPS = (5, 6), (11, 12)
_LIMBS = ((7, 9), (8, 10), (13, 15), (14, 16))  # elbow-wrist and knee-ankle of each side
_ANKLES = (15, 16)
_FACE = (0, 1, 2, 3, 4)


class RejectReason(str, Enum):
    NO_BODY = "no_body"  # too few observations show a torso and a limb
    ON_ANOTHER = "on_another_person"  # a small box on someone else's head
    UPSIDE_DOWN_COPY = "upside_down_copy"  # an upside-down pose over a person standing upright
    SEARCH_TOO_SMALL = "search_too_small"  # found only by a confirmed child's search, far smaller than the people beside it


@dataclass(frozen=True)
class BodyCues:
    """What support needs of one detection, kept per observation instead of its keypoints."""

    supported: bool  # a body, not inverted
    face: tuple[float, float] | None  # mean of the confident face keypoints, px
    body: bool = False  # a torso and a limb, whichever way up
    orientation: Orientation = Orientation.NONE


def body_cues(keypoints: np.ndarray, box, min_confidence: float) -> BodyCues:
    """Body support and face of one detection.

    Args:
        keypoints: (23, 3) pixels and confidence.
        box: x0, y0, x1, y1 pixels.
        min_confidence: confidence a keypoint needs.
    """
    points = np.asarray(keypoints, dtype=np.float64)
    x0, y0, x1, y1 = box
    # Half a pixel of slack at least: a box spans its keypoints, which may sit exactly on its edge.
    slack = max(0.5, INSIDE_SLACK * max(x1 - x0, y1 - y0))
    inside = (points[:, 0] >= x0 - slack) & (points[:, 0] <= x1 + slack) & (points[:, 1] >= y0 - slack) & (points[:, 1] <= y1 + slack)
    seen = (points[:, 2] >= min_confidence) & inside
    face_seen = [k for k in _FACE if seen[k]]
    face = tuple(map(float, points[face_seen, :2].mean(0))) if face_seen else None
    # Head and shoulders count as a torso: an infant at a table shows no hips. A lone arm at the
    # frame's edge shows one shoulder and no face.
    torso = (any(seen[k] for k in _SHOULDERS) and any(seen[k] for k in _HIPS)) or (all(seen[k] for k in _SHOULDERS) and len(face_seen) >= 2)
    limbs = sum(1 for joint, end in _LIMBS if seen[joint] and seen[end])
    body = torso and limbs >= 1 and has_head(points, seen)
    orientation = orientation_of(points, seen)
    return BodyCues(body and orientation != Orientation.INVERTED, face, body, orientation)  # type: ignore[arg-type]


def has_head(points: np.ndarray, seen: np.ndarray) -> bool:
    """Whether one detection's face could be a head on its body: False only where its face
    points close up to a dot (:data:`HEAD_MIN_EXTENT`) lying on its shoulders
    (:data:`HEAD_MIN_OFFSET`); True where too little is seen to tell (fewer than three face
    points, or not both shoulders).

    Args:
        points: (23, 3) pixels and confidence.
        seen: (23,) which keypoints count.
    """
    face = [k for k in _FACE if seen[k]]
    if len(face) < 3 or not all(seen[k] for k in _SHOULDERS):
        return True
    shoulders = points[list(_SHOULDERS), :2]  # (2, 2) px
    shoulder_mid = shoulders.mean(0)
    size = float(np.hypot(*(shoulders[0] - shoulders[1])))
    hips = [k for k in _HIPS if seen[k]]
    if hips:
        size = max(size, float(np.hypot(*(shoulder_mid - points[hips, :2].mean(0)))))
    if size < 1e-6:
        return True
    xy = points[face, :2]  # (F, 2) px
    extent = float(np.max(np.linalg.norm(xy[:, None] - xy[None], axis=-1)))
    offset = float(np.hypot(*(xy.mean(0) - shoulder_mid)))
    return extent >= HEAD_MIN_EXTENT * size or offset >= HEAD_MIN_OFFSET * size


def orientation_of(points: np.ndarray, seen: np.ndarray) -> Orientation:
    """Which way up one detection is, from its torso's direction and where its legs and face lie.

    Args:
        points: (23, 3) pixels (y down) and confidence.
        seen: (23,) which keypoints count.
    """
    hips = [k for k in _HIPS if seen[k]]
    shoulders = [k for k in _SHOULDERS if seen[k]]
    if not (hips and shoulders):
        return Orientation.NONE
    hip = points[hips, :2].mean(0)
    torso = points[shoulders, :2].mean(0) - hip  # hips to shoulders
    length = float(np.hypot(*torso))
    if length < 1e-6:
        return Orientation.NONE
    tilt = float(torso[1]) / length  # +1: shoulders straight below the hips
    margin = ORIENTATION_MARGIN * length
    # Knees count where ankles are unseen: the kneeling boy's copy had its shins out of view.
    legs = [k for k in _ANKLES if seen[k]] or [k for k in (13, 14) if seen[k]]
    face = [k for k in _FACE if seen[k]]
    legs_up = bool(legs) and float(points[legs, 1].mean()) < hip[1] - margin
    face_down = bool(face) and float(points[face, 1].mean()) > hip[1] + margin
    if tilt >= ORIENTATION_MIN_TILT and (legs_up or (not legs and face_down)):
        return Orientation.INVERTED
    if tilt <= -ORIENTATION_MIN_TILT and not legs_up:
        return Orientation.UPRIGHT
    return Orientation.NONE


def _height(box) -> float:
    return max(box[3] - box[1], 1.0)


def _faces_together(a: Observation, b: Observation) -> bool | None:
    if a.face is None or b.face is None:
        return None
    apart = float(np.hypot(a.face[0] - b.face[0], a.face[1] - b.face[1]))
    return apart <= DUPLICATE_FACES_APART * max(_height(a.box), _height(b.box))


def _same_person(a: Observation, b: Observation) -> bool:
    boxes_a, boxes_b = np.array([a.box]), np.array([b.box])
    iou = float(box_iou(boxes_a, boxes_b)[0, 0])
    together = _faces_together(a, b)
    if together is None:
        return iou >= DUPLICATE_MIN_IOU_FACELESS
    # A ghost: a smaller pose inside someone's box with their face (their upper body found
    # again), whose IoU with them is low however much of it lies inside.
    cover = max(float(box_cover(boxes_a, boxes_b)[0, 0]), float(box_cover(boxes_b, boxes_a)[0, 0]))
    return together and (iou >= DUPLICATE_MIN_IOU or cover >= DUPLICATE_MIN_COVER)


def _on_head(small: Observation, big: Observation) -> bool:
    if _height(small.box) > HEAD_MAX_HEIGHT_RATIO * _height(big.box):
        return False
    if float(box_cover(np.array([small.box]), np.array([big.box]))[0, 0]) < HEAD_MIN_COVER:
        return False
    if big.face is None:
        return False
    centre = ((small.box[0] + small.box[2]) / 2, (small.box[1] + small.box[3]) / 2)
    return float(np.hypot(centre[0] - big.face[0], centre[1] - big.face[1])) <= HEAD_MAX_FACE_DISTANCE * _height(big.box)


@dataclass
class Judgement:
    """What :func:`judge_tracks` made of a clip's tracks."""

    tracks: dict[int, list[tuple[int, int]]]  # track -> its (frame, index) keys after absorbing duplicates
    absorbed: dict[int, int]  # absorbed track -> the track that absorbed it
    dropped: set[tuple[int, int]]  # observations of absorbed tracks where the absorbing one had its own
    rejected: dict[int, RejectReason]
    inverted: set[int] = field(default_factory=set)  # kept tracks upside down for real (a handstand)

    def against_orientation(self, track: int, observation: Observation) -> bool:
        """Whether an observation of ``track`` is upside down in a track that is not: the
        detector's flip, never to be fitted."""
        return track not in self.inverted and observation.orientation == Orientation.INVERTED


def is_inverted(observations: "Sequence[Observation]") -> bool:
    """Whether a track is upside down for most of its length (see the module docstring)."""
    inverted = sum(o.orientation == Orientation.INVERTED for o in observations)
    upright = sum(o.orientation == Orientation.UPRIGHT for o in observations)
    return inverted > upright and inverted >= INVERTED_MIN_SHARE * len(observations)


def supported_count(observations: "Sequence[Observation]", inverted: bool) -> int:
    """Supported observations; an upside-down track's inverted ones count."""
    if inverted:
        return sum(o.body and o.orientation != Orientation.UPRIGHT for o in observations)
    return sum(o.supported for o in observations)


def _copies(a: Observation, b: Observation) -> bool:
    """Whether ``a`` lies over ``b`` as a copy of them would: much the same size, overlapping."""
    if max(_height(a.box), _height(b.box)) > INVERTED_MAX_SIZE_RATIO * min(_height(a.box), _height(b.box)):
        return False
    boxes_a, boxes_b = np.array([a.box]), np.array([b.box])
    cover = max(float(box_cover(boxes_a, boxes_b)[0, 0]), float(box_cover(boxes_b, boxes_a)[0, 0]))
    return max(float(box_iou(boxes_a, boxes_b)[0, 0]), cover) >= INVERTED_MIN_OVERLAP


def judge_tracks(views: "dict[int, list[Observation]]", min_frames: int) -> Judgement:
    """Absorb duplicate tracks, then reject tracks that are not people.

    Args:
        views: track id -> its observations (one per frame, frame order).
        min_frames: supported observations a person needs.
    """
    by_frame = {t: {v.frame: v for v in vs} for t, vs in views.items()}
    support = {t: sum(v.supported for v in vs) for t, vs in views.items()}
    absorbed: dict[int, int] = {}
    dropped: set[tuple[int, int]] = set()
    # Strongest first, so a duplicate joins the track that shows the body best.
    order = sorted(views, key=lambda t: (-support[t], -len(views[t]), t))
    for i, strong in enumerate(order):
        if strong in absorbed:
            continue
        for weak in order[i + 1 :]:
            if weak in absorbed:
                continue
            shared = by_frame[strong].keys() & by_frame[weak].keys()
            if not shared:
                continue
            same = sum(_same_person(by_frame[strong][f], by_frame[weak][f]) for f in shared)
            if same < DUPLICATE_MIN_FRAMES_SHARE * len(shared):
                continue
            absorbed[weak] = strong
            for frame, view in by_frame[weak].items():
                if frame in by_frame[strong]:
                    dropped.add((view.frame, view.index))
                else:
                    by_frame[strong][frame] = view
            support[strong] = sum(v.supported for v in by_frame[strong].values())
    kept = {t: dict(sorted(by_frame[t].items())) for t in views if t not in absorbed}
    inverted = {t for t, frames in kept.items() if is_inverted(list(frames.values()))}
    rejected: dict[int, RejectReason] = {}
    for track, frames in kept.items():
        supported = supported_count(list(frames.values()), track in inverted)
        if supported < min_frames or supported < MIN_SUPPORTED_SHARE * len(frames):
            rejected[track] = RejectReason.NO_BODY
    # Upright people first, so an upside-down copy is judged against people who stay.
    for track in sorted(inverted - rejected.keys()):
        frames = kept[track]
        for other in kept:
            if other in inverted or other in rejected:
                continue
            shared = frames.keys() & kept[other].keys()
            if len(shared) < INVERTED_MIN_FRAMES_SHARE * len(frames):
                continue
            if sum(_copies(frames[f], kept[other][f]) for f in shared) >= INVERTED_MIN_FRAMES_SHARE * len(shared):
                rejected[track] = RejectReason.UPSIDE_DOWN_COPY
                break
    for track, frames in kept.items():
        if track in rejected:
            continue
        for other, other_frames in kept.items():
            if other == track or other in rejected:
                continue
            shared = frames.keys() & other_frames.keys()
            if len(shared) < HEAD_MIN_FRAMES_SHARE * len(frames):
                continue
            on_head = sum(_on_head(frames[f], other_frames[f]) for f in shared)
            if on_head >= HEAD_MIN_FRAMES_SHARE * len(shared):
                rejected[track] = RejectReason.ON_ANOTHER
                break
    tracks = {t: [(v.frame, v.index) for v in frames.values()] for t, frames in kept.items()}
    return Judgement(tracks=tracks, absorbed=absorbed, dropped=dropped, rejected=rejected, inverted=inverted - rejected.keys())
