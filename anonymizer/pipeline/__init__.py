"""The pipeline: one typed config composed of every stage's, an executor, and the runner."""
