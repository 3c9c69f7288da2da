"""Detect: 2D keypoint detectors behind one small interface, importers and keypoint layouts.

Importing this package loads no model and no heavy library: mediapipe and onnxruntime are
imported only when a detector is made.
"""
