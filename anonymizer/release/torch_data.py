"""PyTorch datasets over a release's frames, or windows of consecutive frames."""

from __future__ import annotations

from collections import OrderedDict
from typing import Any, Sequence

import numpy as np
import torch
from torch.utils.data import Dataset

from anonymizer.release.errors import ReleaseError

DEFAULT_FIELDS = ("global_orient", "transl", "body_pose", "joints3d", "keypoints2d", "has_keypoints", "observed")


class FrameDataset(Dataset):
    """Items are frames (``window=None``) or windows of ``window`` consecutive frames of one session.

    Each item is a dict: every field in ``fields`` as a tensor (``(…)`` per frame, ``(W, …)`` per
    window), plus the session's ``phenotype`` (P,) shape parameters and ``intrinsics`` (3, 3) K
    (pixels; ``image_size`` is (width, height)), which are constant over a session, its
    ``world_from_camera`` (4, 4; NaN where ``has_world`` is False: no calibrated camera and floor),
    and ``subject_id``, ``session_id`` (str) and ``frame`` (the first frame). The world-frame
    fields (``transl_world``, ``global_orient_world``, ``joints3d_world``) are asked for by name. Windows
    start every ``stride`` frames and never cross sessions; sessions shorter than ``window``
    give none. Sessions' arrays are read on first use and the ``cache_sessions`` most recent kept.
    """

    def __init__(
        self,
        release,
        window: int | None = None,
        stride: int = 1,
        fields: Sequence[str] | None = None,
        cache_sessions: int = 8,
    ):
        if window is not None and window < 1:
            raise ReleaseError(f"window must be at least 1, got {window}")
        if stride < 1:
            raise ReleaseError(f"stride must be at least 1, got {stride}")
        self.release = release
        self.window = window
        self.fields = tuple(fields or DEFAULT_FIELDS)
        self._sessions = release.sessions
        length = window or 1
        starts = [np.arange(0, s.n_frames - length + 1, stride if window else 1) for s in self._sessions]
        self._index = np.concatenate(
            [np.stack([np.full(len(x), i), x], 1) for i, x in enumerate(starts) if len(x)] or [np.zeros((0, 2), int)]
        ).astype(np.int64)
        self._cache: OrderedDict[int, dict[str, np.ndarray]] = OrderedDict()
        self._cache_size = cache_sessions

    def __len__(self) -> int:
        return len(self._index)

    def _arrays(self, session: int) -> dict[str, np.ndarray]:
        if session in self._cache:
            self._cache.move_to_end(session)
            return self._cache[session]
        arrays = self._sessions[session].arrays(list(dict.fromkeys(("frame", *self.fields))))
        self._cache[session] = arrays
        if len(self._cache) > self._cache_size:
            self._cache.popitem(last=False)
        return arrays

    def __getitem__(self, index: int) -> dict[str, Any]:
        if not -len(self) <= index < len(self):
            raise IndexError(index)
        session, start = (int(v) for v in self._index[index])
        arrays = self._arrays(session)
        rows = slice(start, start + self.window) if self.window else start
        item: dict[str, Any] = {name: torch.from_numpy(np.ascontiguousarray(arrays[name][rows])) for name in self.fields}
        record = self._sessions[session].document
        item["phenotype"] = torch.tensor(list(record.phenotype.values()), dtype=torch.float32)
        item["intrinsics"] = torch.from_numpy(record.camera.intrinsics)
        item["image_size"] = torch.tensor([record.camera.width, record.camera.height], dtype=torch.int64)
        world = record.world.world_from_camera if record.world is not None else np.full((4, 4), np.nan)
        item["world_from_camera"] = torch.from_numpy(world.astype(np.float32))
        item["has_world"] = record.world is not None
        item["subject_id"] = self._sessions[session].subject.subject_id
        item["session_id"] = self._sessions[session].session_id
        item["frame"] = int(arrays["frame"][start])
        return item
