"""Read a released dataset: subjects, sessions, frames as numpy arrays, PyTorch datasets, meshes.

```python
import anonymizer.release
release = anonymizer.release.open("path/to/release")
subject = next(iter(release.subjects.values()))
session = next(iter(subject.sessions.values()))
motion = session.arrays()  # numpy: motion["body_pose"] is (frames, bones, 3)
```

``path`` is a release folder (``<name>/<version>/``, the one holding ``manifest.json``) or a
folder holding exactly one release below it. Frames come from the Parquet frame table;
:meth:`Session.read_mcap` reads the MCAP shard instead, every CRC checked. Meshes are not stored
per frame: :meth:`Session.vertices` regenerates them from the stored parameters with the
release's body model (anny needs no licensed file). :func:`verify` rechecks a download.
"""

from __future__ import annotations

from anonymizer.release.reader import Frame, Release, Session, Subject, open, verify
from anonymizer.release.torch_data import FrameDataset

__all__ = ["Frame", "FrameDataset", "Release", "Session", "Subject", "open", "verify"]
