"""A synthetic SMPL-format body model, for the tests of the SMPL-A code paths.

SMPL and the SMPL-A kid template are licensed files that a user downloads; nothing here may ship
them. This module builds a stand-in with exactly the official layout (6,890 vertices, SMPL's 24
joints and kinematic tree, 10 shape directions, 207 pose correctives), so that the loader, the
fit, the renderer and every export run on it unchanged, with SMPL's standard keypoint vertex ids
(:data:`~anonymizer.body.smpl.SMPL_KEYPOINT_VERTEX_IDS`) placed where those points are on a body.

The body is a 1.70 m adult made of one tube per bone (a ring of vertices at each end and along
it), a head and two feet, skinned to the bone that moves each tube and blended towards the next
joint near it. Each joint is the centroid of its ring, so the joint regressor is exact. Shape
directions are a stature scale, a girth scale and smooth random offsets; the pose correctives
are small and smooth. The kid template is the same mesh at 0.55 of the height with a larger
head, as the AGORA kid template is a child in SMPL topology. It is not SMPL: fitted numbers on it
say nothing about SMPL's accuracy, only that the code runs and is exact.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from anonymizer.body.smpl import NUM_BETAS, SMPL_JOINT_NAMES, SMPL_KEYPOINT_VERTEX_IDS, SMPL_VERTEX_COUNT

PARENTS: tuple[int, ...] = (-1, 0, 0, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 9, 9, 12, 13, 14, 16, 17, 18, 19, 20, 21)
# Joints of a 1.70 m adult in SMPL's frame (metres, y up, facing +z, the body's left at +x),
# soles at y = 0 before the mesh is centred.
JOINTS = np.array([
    [0.0, 0.92, 0.0], [0.085, 0.84, 0.0], [-0.085, 0.84, 0.0], [0.0, 1.02, -0.02],
    [0.095, 0.48, 0.01], [-0.095, 0.48, 0.01], [0.0, 1.14, -0.02], [0.095, 0.08, -0.03],
    [-0.095, 0.08, -0.03], [0.0, 1.22, -0.01], [0.11, 0.02, 0.10], [-0.11, 0.02, 0.10],
    [0.0, 1.45, -0.01], [0.07, 1.38, -0.01], [-0.07, 1.38, -0.01], [0.0, 1.55, 0.02],
    [0.18, 1.40, -0.02], [-0.18, 1.40, -0.02], [0.45, 1.40, -0.03], [-0.45, 1.40, -0.03],
    [0.70, 1.40, -0.02], [-0.70, 1.40, -0.02], [0.78, 1.40, -0.02], [-0.78, 1.40, -0.02],
])  # fmt: skip
# Tube radius (m) of the bone ending at each joint.
RADII = np.array([
    0.0, 0.10, 0.10, 0.12, 0.075, 0.075, 0.13, 0.05, 0.05, 0.14, 0.04, 0.04,
    0.06, 0.05, 0.05, 0.05, 0.055, 0.055, 0.045, 0.045, 0.035, 0.035, 0.03, 0.03,
])  # fmt: skip
HEAD_RADIUS = 0.10
RING = 12  # vertices per ring
RINGS_PER_TUBE = 5
# Keypoint vertices relative to their joint (metres), and the joint that carries each.
_KEYPOINT_OFFSETS: dict[str, tuple[int, tuple[float, float, float]]] = {
    "nose": (15, (0.0, 0.04, 0.105)), "left_eye": (15, (0.035, 0.075, 0.09)),
    "right_eye": (15, (-0.035, 0.075, 0.09)), "left_ear": (15, (0.085, 0.06, 0.0)),
    "right_ear": (15, (-0.085, 0.06, 0.0)), "left_big_toe": (10, (-0.025, -0.02, 0.08)),
    "right_big_toe": (11, (0.025, -0.02, 0.08)), "left_small_toe": (10, (0.035, -0.02, 0.06)),
    "right_small_toe": (11, (-0.035, -0.02, 0.06)), "left_heel": (7, (0.0, -0.08, -0.06)),
    "right_heel": (8, (0.0, -0.08, -0.06)),
}  # fmt: skip
ADULT_HEIGHT_M = 1.70
KID_SCALE = 0.55


@dataclass(frozen=True)
class SyntheticSMPLFiles:
    """Paths of a written synthetic model."""

    model_path: Path  # SMPL-format .npz
    kid_template_path: Path  # (6890, 3) .npy


def _frame(axis: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors perpendicular to ``axis`` and to each other."""
    axis = axis / np.linalg.norm(axis)
    helper = np.array([0.0, 0.0, 1.0]) if abs(axis[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    u = np.cross(axis, helper)
    u /= np.linalg.norm(u)
    return u, np.cross(axis, u)


class _Builder:
    """Hands out vertex slots, skipping the reserved keypoint ids, and collects triangles."""

    def __init__(self) -> None:
        self.points = np.zeros((SMPL_VERTEX_COUNT, 3))
        self.weights = np.zeros((SMPL_VERTEX_COUNT, len(PARENTS)))
        self.radial = np.zeros((SMPL_VERTEX_COUNT, 3))  # outward offset from the bone axis
        self.faces: list[tuple[int, int, int]] = []
        self._reserved = set(SMPL_KEYPOINT_VERTEX_IDS.values())
        self._next = 0

    def take(self) -> int:
        while self._next in self._reserved:
            self._next += 1
        if self._next >= SMPL_VERTEX_COUNT:
            raise AssertionError("the synthetic body needs more vertices than SMPL has")
        index = self._next
        self._next += 1
        return index

    def free(self) -> int:
        """Slots not yet handed out."""
        return sum(1 for i in range(self._next, SMPL_VERTEX_COUNT) if i not in self._reserved)

    def ring(self, centre: np.ndarray, axis: np.ndarray, radius: float, weights: dict[int, float]) -> list[int]:
        u, v = _frame(axis)
        ids = []
        for k in range(RING):
            angle = 2 * np.pi * k / RING
            offset = radius * (np.cos(angle) * u + np.sin(angle) * v)
            i = self.take()
            self.points[i] = centre + offset
            self.radial[i] = offset
            for joint, w in weights.items():
                self.weights[i, joint] += w
            ids.append(i)
        return ids

    def stitch(self, a: list[int], b: list[int]) -> None:
        for k in range(RING):
            k1 = (k + 1) % RING
            self.faces.append((a[k], b[k], b[k1]))
            self.faces.append((a[k], b[k1], a[k1]))

    def cap(self, ring: list[int], tip: int) -> None:
        for k in range(RING):
            self.faces.append((ring[k], ring[(k + 1) % RING], tip))

    def point(self, position: np.ndarray, joint: int, index: int | None = None) -> int:
        i = self.take() if index is None else index
        self.points[i] = position
        self.weights[i, joint] = 1.0
        return i


def synthetic_smpl_arrays(seed: int = 0) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """SMPL-format arrays (official keys and shapes) and a kid template, from ``seed``.

    Returns:
        (arrays for an ``.npz`` model file, (6890, 3) kid template).
    """
    rng = np.random.default_rng(seed)
    b = _Builder()
    n_joints = len(PARENTS)
    joint_rings: dict[int, list[int]] = {}
    for j in range(1, n_joints):
        p = PARENTS[j]
        start, end = JOINTS[p], JOINTS[j]
        axis = end - start
        radius = RADII[j]
        rings = []
        for r in range(RINGS_PER_TUBE):
            t = r / (RINGS_PER_TUBE - 1)
            # The tube moves with its parent joint's rotation; near the far end it blends into
            # the next joint so bending the joint does not tear the surface.
            blend = max(0.0, (t - 0.6) / 0.4) * 0.5
            rings.append(b.ring(start + t * axis, axis, radius, {p: 1.0 - blend, j: blend}))
        for a, c in zip(rings, rings[1:]):
            b.stitch(a, c)
        joint_rings.setdefault(j, rings[-1])
        if p == 0:
            joint_rings.setdefault(0, rings[0])  # the pelvis is the centre of its first tube's start
    # Head: a closed capsule above the head joint, carried by the head.
    head = JOINTS[15]
    up = np.array([0.0, 1.0, 0.0])
    head_rings = [b.ring(head + up * (HEAD_RADIUS * np.sin(phi)), up, HEAD_RADIUS * np.cos(phi), {15: 1.0}) for phi in np.linspace(-0.9, 1.2, 6)]
    for a, c in zip(head_rings, head_rings[1:]):
        b.stitch(a, c)
    b.cap(head_rings[-1], b.point(head + up * HEAD_RADIUS * 1.45, 15))
    # Hands and feet: a short closed tube beyond the leaf joint.
    for j, direction, length in ((22, (1.0, 0.0, 0.0), 0.08), (23, (-1.0, 0.0, 0.0), 0.08), (10, (0.0, -0.02, 1.0), 0.08), (11, (0.0, -0.02, 1.0), 0.08)):
        d = np.asarray(direction) / np.linalg.norm(direction)
        ring = b.ring(JOINTS[j] + d * length, d, RADII[j] * 0.7, {j: 1.0})
        b.stitch(joint_rings[j], ring)
        b.cap(ring, b.point(JOINTS[j] + d * (length + 0.03), j))
    for name, (joint, offset) in _KEYPOINT_OFFSETS.items():
        b.point(JOINTS[joint] + np.asarray(offset), joint, SMPL_KEYPOINT_VERTEX_IDS[name])
    # Slots left over sit at the pelvis, in no triangle, as isolated vertices do in no real mesh
    # but harmlessly here: they give the file SMPL's vertex count.
    for _ in range(b.free()):
        b.point(JOINTS[0].copy(), 0)

    points = b.points
    soles = points[:, 1].min()
    points[:, 1] -= soles
    # SMPL's template is roughly centred on the origin; the kid direction below subtracts means.
    centre = np.array([0.0, points[:, 1].mean(), 0.0])
    points -= centre
    joints = JOINTS - centre - np.array([0.0, soles, 0.0])
    weights = b.weights / b.weights.sum(1, keepdims=True)

    j_regressor = np.zeros((n_joints, SMPL_VERTEX_COUNT))
    for j, ring in joint_rings.items():
        j_regressor[j, ring] = 1.0 / len(ring)
    # Shape directions: stature about the soles, girth about each bone, then smooth offsets.
    shapedirs = np.zeros((SMPL_VERTEX_COUNT, 3, NUM_BETAS))
    sole_level = points[:, 1].min()
    shapedirs[:, :, 0] = 0.04 * (points - np.array([0.0, sole_level, 0.0]))
    shapedirs[:, :, 1] = 0.15 * b.radial
    per_joint = rng.normal(0.0, 0.006, (n_joints, 3, NUM_BETAS - 2))
    shapedirs[:, :, 2:] = np.einsum("vj,jdk->vdk", weights, per_joint)
    per_feature = rng.normal(0.0, 0.0015, (n_joints, 3, (n_joints - 1) * 9))
    posedirs = np.einsum("vj,jdk->vdk", weights, per_feature)
    kintree = np.array([[4294967295, *PARENTS[1:]], list(range(n_joints))], dtype=np.int64)
    arrays = {
        "v_template": points,
        "shapedirs": shapedirs,
        "posedirs": posedirs,
        "J_regressor": j_regressor,
        "weights": weights,
        "kintree_table": kintree,
        "f": np.asarray(b.faces, dtype=np.uint32),
    }
    assert j_regressor.sum(1).min() > 0.99, "every joint is a ring's centroid"
    assert np.allclose(j_regressor @ points, joints), "the regressor gives the layout's joints"

    # The kid: the adult scaled about its soles, the head kept larger (a child's proportions).
    kid = points - np.array([0.0, sole_level, 0.0])
    head_weight = (weights[:, 15] + 0.5 * weights[:, 12])[:, None]
    neck = joints[12] - np.array([0.0, sole_level, 0.0])
    kid = KID_SCALE * kid + 0.35 * KID_SCALE * head_weight * (kid - neck)
    kid = kid + rng.normal(0.0, 0.001, kid.shape)
    return arrays, kid


def write_synthetic_smpl(folder: str | Path, seed: int = 0) -> SyntheticSMPLFiles:
    """Write ``synthetic_smpl.npz`` and ``synthetic_kid_template.npy`` into ``folder``."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    arrays, kid = synthetic_smpl_arrays(seed)
    model_path, kid_path = folder / "synthetic_smpl.npz", folder / "synthetic_kid_template.npy"
    np.savez(model_path, **arrays)
    np.save(kid_path, kid)
    return SyntheticSMPLFiles(model_path, kid_path)


__all__ = ["SMPL_JOINT_NAMES", "SyntheticSMPLFiles", "synthetic_smpl_arrays", "write_synthetic_smpl"]
