"""Names of a release's files and documents, shared by the writer and the reader.

The reader installs on its own (numpy and pyarrow only), so these live here, in plain Python,
and :mod:`anonymizer.package.release` imports them rather than the other way round.
"""

from __future__ import annotations

MANIFEST_NAME = "manifest.json"
SUBJECT_FILE = "subject.json"
CARD_FILE = "README.md"
LICENSE_FILE = "LICENSE.md"
CROISSANT_FILE = "croissant.json"
SCHEMAS_DIR = "schemas"
DATA_DIR = "data"
SUBJECTS_DIR = "subjects"
CLIPS_DIR = "clips"
VIDEO_FILE = "mesh.mp4"
# format -> suffix of a session's file in subjects/<subject>/
SESSION_SUFFIXES = {"mcap": ".mcap", "usd": ".usdz", "bvh": ".bvh", "gltf": ".glb", "npz": ".npz"}
SCHEMA_ID_PREFIX = "https://anonymizer.invalid/schemas/"
SUBJECT_SCHEMA_ID = SCHEMA_ID_PREFIX + "anonymizer.Subject/1.1.0"
# What the reader reads: 1.0.0 sessions predate the world frame and are in the camera frame alone.
READABLE_SUBJECT_SCHEMA_IDS = (SCHEMA_ID_PREFIX + "anonymizer.Subject/1.0.0", SUBJECT_SCHEMA_ID)
# What the fit's coordinates are; a release states it rather than let users guess.
CAMERA_FRAME = "camera: OpenCV axes of the source camera (x right, y down, z forward), metres; not gravity-aligned"
# The gravity-aligned frame a session has when its camera and floor were calibrated
# (anonymizer.package.world).
WORLD_FRAME = (
    "world: gravity-aligned, z up (gravity is -z), the floor is z = 0, y the camera's viewing direction along the "
    "floor, x = y cross z, origin on the floor under the subject's root at the first frame; metres"
)
NO_WORLD_REASON = "no world frame: no calibrated camera and floor were given, and none is guessed from the pixels"
