"""The shapes stage: the shape every fitted track is released with, fixed once per run.

Between the fit and the render, one run-level unit applies the re-identification mitigation
(``[audit.reid]``, :class:`~anonymizer.shapes.config.ReidConfig`) to every fitted track of the
run (:mod:`anonymizer.shapes.mitigation`) and seals the result as ``work/shapes/<key>/``
(:mod:`anonymizer.shapes.stage`). The render and package read it; the audit's linkage attack
"after mitigation" reads the same output.
"""
