"""Package: the release gate, per-session shards in every format, the release folder and its checks.

- :mod:`~anonymizer.package.gate`: who may be released (consent, audit, confirmed role; overrides);
- :mod:`~anonymizer.package.session`: a session as writers see it (static facts, frame batches);
- writers, each a context manager that hashes what it wrote: MCAP (:mod:`.mcap_shard`), UsdSkel
  (:mod:`.usd_shard`), Parquet (:mod:`.parquet_shard`), BVH (:mod:`.bvh`), GLB (:mod:`.gltf`);
  the skeleton formats pose a :class:`~anonymizer.package.rig.SkeletonRig`;
- :mod:`~anonymizer.package.release`: the release folder, its manifest and ``verify_release``;
  :mod:`~anonymizer.package.card`: dataset card, licence and Croissant from ``release/`` templates;
  :mod:`~anonymizer.package.signing`: the steward's Ed25519 signature of the manifest;
- :mod:`~anonymizer.package.stage` and :mod:`~anonymizer.package.assemble`: the pipeline's units.

Reading a release is :mod:`anonymizer.release`'s job.
"""
