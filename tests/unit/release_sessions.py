"""Two sessions of two subjects written by the package stage's writers, with mesh videos, for
tests that build whole releases (signature, reproducibility)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from anonymizer.package.assemble import packaged_sessions
from anonymizer.package.config import PackageConfig
from anonymizer.package.release import PackagedSession
from anonymizer.package.stage import write_session
from anonymizer.demo.sessions import synthetic_batches, synthetic_session, with_ids
from anonymizer.render.video import H264Writer

SECRET = b"steward-secret-of-the-tests-0123456789"
OTHER_SECRET = b"somebody-else-entirely-9876543210"
CONFIG = PackageConfig(dataset_name="kids-motion", version="1.0.0")
SESSIONS = (("s0000000000000aaa", "c00000000000000a1", 24), ("s0000000000000bbb", "c00000000000000b1", 18))
# Every kind of file a release holds.
KINDS = (".mcap", ".npz", ".usdz", ".bvh", ".glb", ".parquet", "subject.json", "croissant.json", "README.md", "LICENSE.md", ".schema.json", ".mp4")


def write_packages(work: Path) -> list[PackagedSession]:
    """Two sessions written by the package stage's writers, each with a tiny mesh video."""
    from anonymizer.body.anny_model import AnnyBody
    from anonymizer.package.rig import SkeletonRig

    body = AnnyBody(dtype=torch.float64)
    sessions = []
    for k, (subject, session, n) in enumerate(SESSIONS):
        info = with_ids(synthetic_session(n, first_frame=3 * k), subject, session)
        folder = work / f"package-{k}"
        rig = SkeletonRig.from_anny(body, info.phenotype, info.pose_bones)
        write_session(info, synthetic_batches(info, batch_size=16, seed=k), folder, CONFIG, rig)
        video = folder / "clips" / session / "mesh.mp4"
        video.parent.mkdir(parents=True)
        with H264Writer(video, 32, 24, info.fps, preset="ultrafast") as writer:
            for frame in range(n):
                writer.write(np.full((24, 32, 3), (frame * 9 + 40 * k) % 256, np.uint8))
        sessions.extend(packaged_sessions(folder, {}))
    return sessions


def build_signed_release(root: Path) -> Path:
    """The two sessions packaged under ``root / "work"`` and released (signed with SECRET) under
    ``root / "release"``; returns the release folder."""
    from anonymizer.package.release import build_release
    from anonymizer.package.signing import release_signing_key

    release = build_release(CONFIG, write_packages(root / "work"), root / "release", build="b1", signing_key=release_signing_key(SECRET))
    assert release is not None
    return release
