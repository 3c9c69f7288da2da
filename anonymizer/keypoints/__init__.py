"""Keypoints: 2D body keypoints per frame (MediaPipe BlazePose by default)."""
