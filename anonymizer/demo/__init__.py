"""Demo: synthesise a clip of an anny child with ground truth, for the main job and tests."""
