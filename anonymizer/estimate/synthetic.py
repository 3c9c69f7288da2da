"""Training data the estimator learns from: anny bodies across ages, sizes, postures and views.

Nothing here shares the fit's assumptions: subjects are drawn off the WHO median (height z-scores
to +-3 SD), in postures the fit's priors were not written for (lying supine and prone, swaddled,
held upright, squatting, kneeling, jumping, reaching), seen from the cameras rooms have (low and
high, top-down over a lying infant, rolled). Each sample is a short window of frames of one
subject in one posture, as a track gives: keypoints in the camera frame, metres, before any
detector noise (:mod:`anonymizer.estimate.augment` adds that on the fly, so every epoch sees new
noise).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import Callable

import numpy as np
import torch
from scipy.spatial.transform import Rotation

from anonymizer.body.anny_model import ANNY_TO_CAMERA_FACING, PHENOTYPE_LABELS, POSE_BONES, years_to_age_param

logger = logging.getLogger(__name__)

_AGE = PHENOTYPE_LABELS.index("age")
_HEIGHT = PHENOTYPE_LABELS.index("height")
_GENDER = PHENOTYPE_LABELS.index("gender")

# Age mixture (years): weight, low, high. Infants and young children are over-represented next to
# a population because their proportions change fastest and they are what the archives hold.
AGE_MIXTURE = ((0.30, 0.0, 2.0), (0.20, 2.0, 6.0), (0.15, 6.0, 12.0), (0.10, 12.0, 18.0), (0.25, 18.0, 80.0))
HEIGHT_Z_SD = 1.2  # height z-scores drawn N(0, 1.2) clipped to +-3: the WHO +-2 SD band well covered
HEIGHT_Z_MAX = 3.0


def _bone(name: str) -> int:
    return POSE_BONES.index(name)


def _rotmat(rotvec) -> np.ndarray:
    """(3, 3) rotation of an axis-angle vector (Rodrigues; scipy's per-call overhead is 100x this)."""
    r = np.asarray(rotvec, dtype=np.float64)
    theta = math.sqrt(float(r @ r))
    if theta < 1e-12:
        return np.eye(3)
    k = r / theta
    kx = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + math.sin(theta) * kx + (1 - math.cos(theta)) * (kx @ kx)


def _compose(*rotvecs) -> np.ndarray:
    """(3,) axis-angle of the rotations applied in the given order."""
    total = np.eye(3)
    for r in rotvecs:
        total = _rotmat(r) @ total
    return _rotvec(total)


def _rotvec(rotation: np.ndarray) -> np.ndarray:
    """(3,) axis-angle of a (3, 3) rotation (log map; scipy near a half turn, where it is ill-posed)."""
    cos = min(1.0, max(-1.0, (float(np.trace(rotation)) - 1.0) / 2.0))
    theta = math.acos(cos)
    if theta < 1e-9:
        return np.zeros(3)
    if theta > math.pi - 1e-3:
        return Rotation.from_matrix(rotation).as_rotvec()
    axis = np.array([rotation[2, 1] - rotation[1, 2], rotation[0, 2] - rotation[2, 0], rotation[1, 0] - rotation[0, 1]])
    return axis * (theta / (2.0 * math.sin(theta)))


def _arm(pose: np.ndarray, side: str, raise_rad: float, forward_rad: float, elbow_rad: float) -> None:
    """Set one arm: raised sideways from the body (0 at the side, pi/2 horizontal, pi overhead),
    swung forward (positive) and bent at the elbow, in anny's bone frames."""
    sign = -1.0 if side == "L" else 1.0
    # anny's rest arm hangs 41 degrees out (A-pose); 0.72 rad brings it to the side.
    side_rot = sign * (0.72 - raise_rad)
    pose[_bone(f"upperarm01.{side}")] = _compose((0.0, -side_rot, 0.0), (-forward_rad, 0.0, 0.0))
    pose[_bone(f"lowerarm01.{side}")] = (elbow_rad, 0.0, 0.0)


def _leg(pose: np.ndarray, side: str, hip_flex: float, knee_flex: float, abduct: float = 0.0, ankle: float = 0.0) -> None:
    sign = 1.0 if side == "L" else -1.0
    pose[_bone(f"upperleg01.{side}")] = _compose((0.0, 0.0, sign * abduct), (-hip_flex, 0.0, 0.0))
    pose[_bone(f"lowerleg01.{side}")] = (knee_flex, 0.0, 0.0)
    pose[_bone(f"foot.{side}")] = (ankle, 0.0, 0.0)


def _relaxed_arms(pose, rng, spread=0.25):
    for side in "LR":
        _arm(pose, side, abs(rng.normal(0.1, spread)), rng.normal(0.1, spread), abs(rng.normal(0.3, 0.25)))


def _stand(rng):
    pose = np.zeros((len(POSE_BONES), 3))
    _relaxed_arms(pose, rng)
    for side in "LR":
        _leg(pose, side, rng.normal(0.0, 0.08), abs(rng.normal(0.05, 0.08)), rng.normal(0.05, 0.05))
    return pose, 0.0


def _walk(rng):
    pose = np.zeros((len(POSE_BONES), 3))
    cycle = rng.uniform(0, 1)
    stride = rng.uniform(0.5, 1.3)
    for side, offset in (("L", 0.0), ("R", 0.5)):
        c = 2 * math.pi * (cycle + offset)
        hip = stride * 0.35 * math.sin(c) + 0.1
        knee = max(0.05, 0.6 * stride * (0.5 - 0.5 * math.cos(c + 0.8)))
        _leg(pose, side, hip, knee, 0.03)
        _arm(pose, side, 0.1, -0.6 * stride * 0.35 * math.sin(c), 0.3 + 0.3 * stride)
    return pose, 0.0


def _reach(rng):
    pose, _ = _stand(rng)
    sides = rng.choice(["L", "R", "LR"])
    for side in sides:
        _arm(pose, side, rng.uniform(0.0, 2.6), rng.uniform(-0.3, 1.6), rng.uniform(0.0, 1.4))
    pose[_bone("spine02")] = (rng.normal(0.15, 0.15), rng.normal(0, 0.15), rng.normal(0, 0.1))
    return pose, 0.0


def _arms_up(rng):
    pose, _ = _stand(rng)
    for side in "LR":
        _arm(pose, side, rng.uniform(2.3, 3.0), rng.normal(0.2, 0.3), rng.uniform(0.0, 0.6))
    return pose, 0.0


def _jump(rng):
    pose = np.zeros((len(POSE_BONES), 3))
    up = rng.uniform() < 0.5
    for side in "LR":
        _arm(pose, side, rng.uniform(1.8, 3.0) if up else rng.uniform(0.3, 1.6), rng.normal(0.2, 0.4), rng.uniform(0.0, 0.8))
        _leg(pose, side, rng.uniform(0.1, 1.0), rng.uniform(0.2, 1.4), rng.uniform(0.0, 0.4) if rng.uniform() < 0.4 else 0.05, rng.uniform(-0.6, 0.1))
    return pose, rng.uniform(-0.1, 0.2)


def _squat(rng):
    pose = np.zeros((len(POSE_BONES), 3))
    hip, knee = rng.uniform(1.4, 2.2), rng.uniform(1.6, 2.5)
    for side in "LR":
        _leg(pose, side, hip + rng.normal(0, 0.1), knee + rng.normal(0, 0.1), rng.uniform(0.1, 0.5), rng.uniform(-0.6, -0.1))
        _arm(pose, side, rng.uniform(0.0, 1.0), rng.uniform(0.3, 1.5), rng.uniform(0.2, 1.5))
    return pose, rng.uniform(0.2, 0.6)


def _kneel(rng):
    pose = np.zeros((len(POSE_BONES), 3))
    on_heels = rng.uniform() < 0.5
    for side in "LR":
        if on_heels:
            _leg(pose, side, rng.uniform(0.3, 0.9), rng.uniform(2.2, 2.6), 0.1)
        else:
            _leg(pose, side, rng.uniform(-0.1, 0.3), rng.uniform(1.4, 1.8), 0.1)
    _relaxed_arms(pose, rng, 0.5)
    return pose, rng.uniform(-0.1, 0.3)


def _sit_floor(rng):
    pose = np.zeros((len(POSE_BONES), 3))
    crossed = rng.uniform() < 0.4
    for side in "LR":
        if crossed:
            _leg(pose, side, rng.uniform(1.2, 1.7), rng.uniform(1.8, 2.4), rng.uniform(0.6, 1.0))
        else:
            _leg(pose, side, rng.uniform(1.3, 1.7), rng.uniform(0.0, 1.0), rng.uniform(0.1, 0.6))
    _relaxed_arms(pose, rng, 0.5)
    pose[_bone("spine02")] = (rng.normal(0.1, 0.15), 0.0, rng.normal(0, 0.1))
    return pose, 0.0


def _sit_chair(rng):
    pose = np.zeros((len(POSE_BONES), 3))
    for side in "LR":
        _leg(pose, side, rng.uniform(1.3, 1.7), rng.uniform(1.2, 1.8), rng.uniform(0.0, 0.3))
    _relaxed_arms(pose, rng, 0.5)
    return pose, rng.uniform(-0.1, 0.2)


def _crawl(rng):
    pose = np.zeros((len(POSE_BONES), 3))
    step = rng.uniform(-1, 1)
    for side, sign in (("L", 1.0), ("R", -1.0)):
        _leg(pose, side, 1.45 + 0.2 * sign * step, rng.uniform(1.3, 1.7), 0.1)
        pose[_bone(f"upperarm01.{side}")] = _compose((0.0, 0.2 * sign, 0.0), (-1.45 + 0.2 * sign * step, 0.0, 0.0))
        pose[_bone(f"lowerarm01.{side}")] = (rng.uniform(0.0, 0.3), 0.0, 0.0)
    pose[_bone("neck01")] = (rng.uniform(-0.7, -0.2), rng.normal(0, 0.2), 0.0)
    pose[_bone("head")] = (rng.uniform(-0.5, 0.0), rng.normal(0, 0.2), 0.0)
    return pose, math.pi / 2 + rng.normal(0, 0.1)


def _supine(rng):
    """Lying on the back, limbs free: an infant's kicking legs and waving arms."""
    pose = np.zeros((len(POSE_BONES), 3))
    for side in "LR":
        _leg(pose, side, rng.uniform(-0.1, 1.7), rng.uniform(0.0, 2.0), rng.uniform(0.0, 0.9), rng.uniform(-0.5, 0.3))
        _arm(pose, side, rng.uniform(0.0, 2.8), rng.uniform(-0.5, 1.6), rng.uniform(0.0, 2.0))
    pose[_bone("head")] = (rng.normal(0, 0.2), rng.normal(0, 0.5), rng.normal(0, 0.2))
    return pose, -math.pi / 2 + rng.normal(0, 0.15)


def _prone(rng):
    """Lying face down, often head and chest lifted on the forearms."""
    pose = np.zeros((len(POSE_BONES), 3))
    for side in "LR":
        _leg(pose, side, rng.uniform(-0.3, 0.5), rng.uniform(0.0, 1.2), rng.uniform(0.0, 0.6))
        _arm(pose, side, rng.uniform(0.5, 2.5), rng.uniform(0.0, 1.5), rng.uniform(0.5, 2.2))
    pose[_bone("spine02")] = (rng.uniform(-0.5, 0.0), 0.0, 0.0)
    pose[_bone("neck01")] = (rng.uniform(-0.8, 0.0), rng.normal(0, 0.3), 0.0)
    return pose, math.pi / 2 + rng.normal(0, 0.15)


def _swaddled(rng):
    """Limbs held still against the body, lying or held upright."""
    pose = np.zeros((len(POSE_BONES), 3))
    for side in "LR":
        _leg(pose, side, rng.uniform(0.0, 0.3), rng.uniform(0.0, 0.3), 0.0)
        _arm(pose, side, 0.0, rng.uniform(0.0, 0.6), rng.uniform(0.2, 2.0))
    lying = rng.uniform() < 0.7
    return pose, (-math.pi / 2 if lying else 0.0) + rng.normal(0, 0.15)


def _held_upright(rng):
    """Held under the arms or on a hip: legs dangling, arms free."""
    pose = np.zeros((len(POSE_BONES), 3))
    for side in "LR":
        _leg(pose, side, rng.uniform(0.0, 1.2), rng.uniform(0.2, 1.5), rng.uniform(0.1, 0.6))
        _arm(pose, side, rng.uniform(0.3, 2.2), rng.uniform(-0.2, 1.2), rng.uniform(0.2, 1.8))
    return pose, rng.normal(0, 0.2)


POSTURES: dict[str, Callable[[np.random.Generator], tuple[np.ndarray, float]]] = {
    "stand": _stand, "walk": _walk, "reach": _reach, "arms_up": _arms_up, "jump": _jump, "squat": _squat,
    "kneel": _kneel, "sit_floor": _sit_floor, "sit_chair": _sit_chair, "crawl": _crawl, "supine": _supine,
    "prone": _prone, "swaddled": _swaddled, "held_upright": _held_upright,
}  # fmt: skip
LYING = frozenset({"crawl", "supine", "prone", "swaddled"})

# Posture weights by age band (upper bound in years): what each age is filmed doing.
_POSTURE_WEIGHTS = (
    (0.5, {"supine": 0.35, "prone": 0.15, "swaddled": 0.15, "held_upright": 0.2, "sit_floor": 0.05, "crawl": 0.1}),
    (1.5, {"supine": 0.15, "prone": 0.1, "crawl": 0.2, "sit_floor": 0.2, "held_upright": 0.1, "stand": 0.1, "walk": 0.05, "reach": 0.05, "kneel": 0.05}),
    (6.0, {"stand": 0.15, "walk": 0.15, "reach": 0.1, "arms_up": 0.05, "jump": 0.05, "squat": 0.1, "kneel": 0.05, "sit_floor": 0.1,
           "sit_chair": 0.05, "crawl": 0.05, "supine": 0.05, "prone": 0.05, "held_upright": 0.05}),
    (200.0, {"stand": 0.2, "walk": 0.2, "reach": 0.1, "arms_up": 0.05, "jump": 0.05, "squat": 0.05, "kneel": 0.05, "sit_floor": 0.05,
             "sit_chair": 0.1, "supine": 0.05, "prone": 0.03, "crawl": 0.02, "held_upright": 0.05}),
)  # fmt: skip


def posture_for_age(years: float, rng: np.random.Generator) -> str:
    for upper, weights in _POSTURE_WEIGHTS:
        if years < upper:
            names = list(weights)
            p = np.array([weights[n] for n in names])
            return str(rng.choice(names, p=p / p.sum()))
    raise AssertionError("the last age band is open-ended")


@dataclass
class SyntheticSet:
    """Windows of frames, each of one subject in one posture seen by one camera.

    ``keypoints3d`` are in the camera frame (x right, y down, z forward), metres; ``focal`` is the
    pinhole focal length in pixels of a 640-pixel-wide image each window is projected with.
    """

    keypoints3d: np.ndarray  # (N, T, 23, 3) float32
    focal: np.ndarray  # (N,) float32 px
    phenotype: np.ndarray  # (N, 6) float32 anny phenotype, PHENOTYPE_LABELS order
    height_m: np.ndarray  # (N,) float32 standing height
    age_years: np.ndarray  # (N,) float32
    global_orient: np.ndarray  # (N, T, 3) float32 axis-angle, camera frame
    body_pose: np.ndarray  # (N, T, 16, 3) float32 axis-angle
    posture: np.ndarray  # (N,) int16 index into POSTURES

    def __len__(self) -> int:
        return len(self.focal)

    def arrays(self) -> dict[str, np.ndarray]:
        return {k: getattr(self, k) for k in ("keypoints3d", "focal", "phenotype", "height_m", "age_years", "global_orient", "body_pose", "posture")}


def sample_subjects(n: int, rng: np.random.Generator, body) -> tuple[np.ndarray, np.ndarray]:
    """(n, 6) anny phenotypes with WHO-distributed heights for their age and sex, and (n,) ages.

    anny's height is linear in its height parameter at a fixed rest of the phenotype, so two
    rest models (parameter 0 and 1) give the parameter of any target height exactly.
    """
    from anonymizer.body.growth import height_for_age

    weights = np.array([w for w, _, _ in AGE_MIXTURE])
    band = rng.choice(len(AGE_MIXTURE), size=n, p=weights / weights.sum())
    lo = np.array([AGE_MIXTURE[b][1] for b in band])
    hi = np.array([AGE_MIXTURE[b][2] for b in band])
    years = rng.uniform(lo, hi)
    pheno = np.empty((n, len(PHENOTYPE_LABELS)))
    pheno[:, _GENDER] = rng.uniform(0.0, 1.0, n)
    pheno[:, PHENOTYPE_LABELS.index("muscle")] = rng.uniform(0.15, 0.85, n)
    pheno[:, PHENOTYPE_LABELS.index("weight")] = rng.uniform(0.15, 0.85, n)
    pheno[:, PHENOTYPE_LABELS.index("proportions")] = rng.uniform(0.2, 0.8, n)
    pheno[:, _AGE] = years_to_age_param(torch.as_tensor(years, dtype=torch.float64)).numpy()
    z = np.clip(rng.normal(0.0, HEIGHT_Z_SD, n), -HEIGHT_Z_MAX, HEIGHT_Z_MAX)
    target = np.array([height_for_age(y * 12, "female" if g > 0.5 else "male")[0] for y, g in zip(years, pheno[:, _GENDER])])
    sd = np.array([height_for_age(y * 12, "female" if g > 0.5 else "male")[1] for y, g in zip(years, pheno[:, _GENDER])])
    target = target + z * sd
    ends = np.repeat(pheno, 2, axis=0)
    ends[:, _HEIGHT] = np.tile([0.0, 1.0], n)
    with torch.no_grad():
        h = body.height(torch.as_tensor(ends, dtype=body.dtype)).double().numpy().reshape(n, 2)
    pheno[:, _HEIGHT] = np.clip((target - h[:, 0]) / (h[:, 1] - h[:, 0]), 0.0, 1.0)
    return pheno, years


def _camera_rotation(posture_pitch: float, lying: bool, rng: np.random.Generator) -> np.ndarray:
    """(3, 3) body-to-camera rotation: the body's own posture pitch and yaw, then the camera's
    elevation (looking down is positive) and roll."""
    yaw = rng.uniform(-math.pi, math.pi)
    if lying and rng.uniform() < 0.4:
        elevation = rng.uniform(math.radians(60), math.radians(90))  # over a mat, a cot, an incubator
    elif lying:
        elevation = rng.uniform(math.radians(10), math.radians(60))
    else:
        elevation = rng.uniform(math.radians(-10), math.radians(45))
    roll = rng.normal(0.0, math.radians(6)) if rng.uniform() < 0.85 else rng.uniform(-math.pi / 4, math.pi / 4)
    facing = ANNY_TO_CAMERA_FACING.numpy()
    world = _rotmat((0.0, yaw, 0.0)) @ facing @ _rotmat((posture_pitch, 0.0, 0.0))
    return _rotmat((0.0, 0.0, roll)) @ _rotmat((elevation, 0.0, 0.0)) @ world


def generate(
    n_subjects: int,
    *,
    windows_per_subject: int = 2,
    frames: int = 4,
    seed: int = 0,
    body=None,
    batch: int = 256,
    progress: Callable[[int], None] | None = None,
) -> SyntheticSet:
    """``n_subjects * windows_per_subject`` windows of ``frames`` frames each.

    Within a window the subject moves a little (pose jitter, a walker's gait advances) and the
    camera is fixed, as in consecutive frames of a track.
    """
    if body is None:
        from anonymizer.body.registry import load_body_model

        body = load_body_model("anny")
    rng = np.random.default_rng(seed)
    names = list(POSTURES)
    out: dict[str, list[np.ndarray]] = {k: [] for k in ("keypoints3d", "focal", "phenotype", "height_m", "age_years", "global_orient", "body_pose", "posture")}
    done = 0
    while done < n_subjects:
        p = min(batch, n_subjects - done)
        pheno, years = sample_subjects(p, rng, body)
        n_win = p * windows_per_subject
        subject = np.repeat(np.arange(p), windows_per_subject)
        rotations = np.zeros((n_win, frames, 3, 3))
        poses = np.zeros((n_win, frames, len(POSE_BONES), 3))
        postures = np.zeros(n_win, dtype=np.int16)
        for w in range(n_win):
            name = posture_for_age(float(years[subject[w]]), rng)
            postures[w] = names.index(name)
            generator = POSTURES[name]
            base, pitch = generator(rng)
            rotation = _camera_rotation(pitch, name in LYING or abs(pitch) > 1.0, rng)
            for t in range(frames):
                # Consecutive frames: the same posture moving a little (a walker's own next step).
                pose = generator(rng)[0] if name == "walk" and t > 0 and rng.uniform() < 0.3 else base
                poses[w, t] = pose + rng.normal(0.0, 0.05, pose.shape)
                rotations[w, t] = _rotmat(rng.normal(0.0, math.radians(2.0), 3)) @ rotation
        orients = Rotation.from_matrix(rotations.reshape(-1, 3, 3)).as_rotvec().reshape(n_win, frames, 3)
        frame_subject = torch.as_tensor(np.repeat(subject, frames))
        with torch.no_grad():
            kp, heights = body.pose_subjects(
                torch.as_tensor(pheno, dtype=body.dtype),
                frame_subject,
                torch.as_tensor(orients.reshape(-1, 3), dtype=body.dtype),
                torch.zeros(n_win * frames, 3, dtype=body.dtype),
                torch.as_tensor(poses.reshape(-1, len(POSE_BONES), 3), dtype=body.dtype),
            )
        kp = kp.double().numpy().reshape(n_win, frames, -1, 3)
        heights = heights.double().numpy()
        # Place each window in front of the camera: distance grows with size, so people fill
        # from a fifth to most of a frame; off-centre by up to a third of the view.
        fov = rng.uniform(math.radians(40), math.radians(90), n_win)
        focal = 320.0 / np.tan(fov / 2)
        size = heights[subject]
        distance = rng.uniform(1.2, 5.0, n_win) * np.sqrt(size / 1.0) + 0.5
        centre = kp.mean(axis=(1, 2))
        offset = np.stack([rng.uniform(-0.3, 0.3, n_win) * distance * 320 / focal, rng.uniform(-0.2, 0.2, n_win) * distance * 320 / focal, distance], axis=1)
        kp = kp - centre[:, None, None, :] + offset[:, None, None, :]
        out["keypoints3d"].append(kp.astype(np.float32))
        out["focal"].append(focal.astype(np.float32))
        out["phenotype"].append(pheno[subject].astype(np.float32))
        out["height_m"].append(size.astype(np.float32))
        out["age_years"].append(years[subject].astype(np.float32))
        out["global_orient"].append(orients.astype(np.float32))
        out["body_pose"].append(poses.astype(np.float32))
        out["posture"].append(postures)
        done += p
        if progress is not None:
            progress(p)
    return SyntheticSet(**{k: np.concatenate(v) for k, v in out.items()})
