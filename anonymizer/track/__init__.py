"""Track: associate per-frame detections into tracks (ByteTrack-style), flag weak frames, assign roles."""
