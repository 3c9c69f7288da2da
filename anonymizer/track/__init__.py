"""Track: associate per-frame detections into tracks."""
