"""Audit: what an ethics reviewer decides a release on.

Per clip (the audit stage): the mesh video's agreement with the fit (keypoints re-detected on it
against those the fit was fitted to; not accuracy), and a
pixel-leak check of every rendered frame against the render model and its source frame. Per run
(:mod:`anonymizer.audit.review`, run by :mod:`anonymizer.pipeline.audit` for ``anonymizer audit``): action preservation through model
adapters (:mod:`anonymizer.audit.adapters`), a re-identification linkage attack with a shape
mitigation, the metadata scan, and the JSON and HTML reports with their gates.
"""
