"""Read a released dataset: subjects, sessions, frames as numpy arrays, PyTorch datasets, meshes.

```python
import anonymizer.release
release = anonymizer.release.open("path/to/release")
subject = next(iter(release.subjects.values()))
session = next(iter(subject.sessions.values()))
motion = session.arrays()  # numpy: motion["body_pose"] is (frames, bones, 3)
```

``path`` is a release folder (``<name>/<version>/``, the one holding ``manifest.json``) or a
folder holding exactly one release below it. Frames come from the Parquet frame table. Meshes
are not stored per frame: :meth:`Session.vertices` regenerates them from the stored parameters
with the release's body model (anny needs no licensed file).

Positions are in the source camera's frame (:attr:`Session.coordinate_frame`), not a
gravity-aligned world frame. The reader needs numpy and pyarrow alone (``pip install
anonymizer-reader``, built from ``reader/`` in the repository; ``[meshes]`` adds the body
model, ``[torch]`` PyTorch). The full package, which sits above this reader, reads the MCAP
shard (``anonymizer.package.mcap_shard.read_session_mcap(session.file("mcap"))``, every CRC
checked) and rechecks a download (``anonymizer verify``, or
``anonymizer.package.release.verify_release``).
"""

from __future__ import annotations

from anonymizer.release.errors import ReleaseError
from anonymizer.release.reader import Frame, Release, Session, Subject, open

__all__ = ["Frame", "FrameDataset", "Release", "ReleaseError", "Session", "Subject", "open"]


def __getattr__(name: str):
    # PyTorch takes seconds to import and is optional: only the dataset class needs it.
    if name == "FrameDataset":
        from anonymizer.release.torch_data import FrameDataset

        return FrameDataset
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
