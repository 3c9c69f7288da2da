"""Demo: synthetic clips and multi-person scenes with ground truth, for the main job, tests and benchmarks."""
