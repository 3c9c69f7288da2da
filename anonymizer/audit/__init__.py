"""Audit: what an ethics reviewer decides a release on.

Per clip (the audit stage): kinematic fidelity of keypoints re-detected on the mesh video, and a
pixel-leak check of every rendered frame against the render model and its source frame. Per run
(:mod:`anonymizer.audit.review`, ``anonymizer audit``): action preservation through model
adapters (:mod:`anonymizer.audit.adapters`), a re-identification linkage attack with a shape
mitigation, the metadata scan, and the JSON and HTML reports with their gates.
"""
