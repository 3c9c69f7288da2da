"""Fit: AionHMR-a body-model fitting to 2D keypoints."""
