"""Render: mesh-only videos, drawn offscreen, encoded as browser-playable H.264."""
