"""Post-hoc merging of track fragments whose motion joins up.

An occlusion longer than the tracker's gap, or a detection it could not match, splits one person
into fragments. Fragment B (starting at frame ``b0``) continues fragment A (ending at ``a1 < b0``)
when the gap is at most ``merge_max_gap_frames``, B's first box centre lies within
``merge_max_distance`` box heights of where A was heading (A's last observations extrapolated
at constant velocity) or of where A was lost (A stopped while unseen), and the two box heights
differ by at most ``merge_max_size_ratio``.
Pairs are merged cheapest first; a fragment continues at most one other and is continued by at
most one, and fragments overlapping in time never merge.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from anonymizer.track.observation import Observation
from anonymizer.track.config import TrackConfig

# Observations at the end of a fragment that its velocity is fitted on.
VELOCITY_WINDOW = 8


@dataclass(frozen=True)
class _Ends:
    first: int
    last: int
    start_centre: np.ndarray  # (2,) px
    start_height: float
    end_centre: np.ndarray
    end_height: float
    velocity: np.ndarray  # (2,) px per frame at the end
    start_velocity: np.ndarray  # (2,) px per frame at the start


def _centre_height(box) -> tuple[np.ndarray, float]:
    return np.array([(box[0] + box[2]) / 2, (box[1] + box[3]) / 2]), max(box[3] - box[1], 1.0)


def _velocity(observations: list[Observation]) -> np.ndarray:
    if len(observations) < 2:
        return np.zeros(2)
    frames = np.array([o.frame for o in observations], dtype=np.float64)
    centres = np.array([_centre_height(o.box)[0] for o in observations])
    if np.ptp(frames) == 0:
        return np.zeros(2)
    return np.array([np.polyfit(frames, centres[:, k], 1)[0] for k in range(2)])


def _ends(observations: list[Observation]) -> _Ends:
    start_centre, start_height = _centre_height(observations[0].box)
    end_centre, end_height = _centre_height(observations[-1].box)
    return _Ends(
        first=observations[0].frame,
        last=observations[-1].frame,
        start_centre=start_centre,
        start_height=start_height,
        end_centre=end_centre,
        end_height=end_height,
        velocity=_velocity(observations[-VELOCITY_WINDOW:]),
        start_velocity=_velocity(observations[:VELOCITY_WINDOW]),
    )


def merge_cost(a: _Ends, b: _Ends, config: TrackConfig) -> float | None:
    """Cost (box heights of mismatch) of B continuing A, or None when it cannot."""
    gap = b.first - a.last
    if gap <= 0 or gap > config.merge_max_gap_frames:
        return None
    ratio = max(a.end_height, b.start_height) / min(a.end_height, b.start_height)
    if ratio > config.merge_max_size_ratio:
        return None
    # Meet in the middle: A carried forward and B carried back over half the gap each. Or A
    # stopped where it was lost: a child who walks behind someone often stops there, and the
    # speed it had, carried over a long gap, would put it far beyond.
    forward = a.end_centre + a.velocity * gap / 2
    backward = b.start_centre - b.start_velocity * gap / 2
    moving = float(np.linalg.norm(forward - backward))
    stopped = float(np.linalg.norm(a.end_centre - b.start_centre))
    distance = min(moving, stopped) / ((a.end_height + b.start_height) / 2)
    if distance > config.merge_max_distance:
        return None
    return distance + 0.1 * (ratio - 1.0)


def merge_fragments(tracks: dict[int, list[Observation]], config: TrackConfig) -> dict[int, int]:
    """Map every raw track id to the id of the track it ends up in (its earliest fragment's id).

    Args:
        tracks: raw track id -> its observations in frame order (none empty).
    """
    ends = {track_id: _ends(observations) for track_id, observations in tracks.items()}
    candidates = []
    for a, end_a in ends.items():
        for b, end_b in ends.items():
            if a != b:
                cost = merge_cost(end_a, end_b, config)
                if cost is not None:
                    candidates.append((cost, a, b))
    successor: dict[int, int] = {}
    predecessor: dict[int, int] = {}
    for cost, a, b in sorted(candidates):
        if a in successor or b in predecessor:
            continue
        successor[a], predecessor[b] = b, a
    # Chains must stay apart in time: a chain's fragments are consecutive by construction.
    root: dict[int, int] = {}
    for track_id in tracks:
        head = track_id
        while head in predecessor:
            head = predecessor[head]
        root[track_id] = head
    return root
