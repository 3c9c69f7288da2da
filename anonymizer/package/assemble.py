"""Assemble the release folder from every clip's package output."""

from __future__ import annotations

import os
import shutil
from pathlib import Path

from anonymizer.core.artifacts import StageStore
from anonymizer.package.release import ReleaseManifest, write_release_manifest


def assemble_release(config, store: StageStore, keys: dict[str, dict[str, str]], final: Path) -> None:
    """Gather every package output into ``<out>/release/`` with its manifest.

    The release is rebuilt in ``release.incomplete/`` and swapped in whole; when it would be
    identical to the one in place (same files, same digests), nothing is touched.
    """
    expected: dict[str, tuple[Path, str]] = {}
    subjects: set[str] = set()
    for clip_id, clip_keys in sorted(keys.items()):
        manifest = store.load("package", clip_keys["package"])
        folder = store.path("package", clip_keys["package"])
        for entry in manifest.files:
            expected[entry.path] = (folder / entry.path, entry.sha256)
        subjects.update(manifest.summary.get("subjects", []))
    current = final / "manifest.json"
    if current.is_file():
        try:
            existing = ReleaseManifest.model_validate_json(current.read_text(encoding="utf-8"))
            if {e.path: e.sha256 for e in existing.files} == {p: d for p, (_, d) in expected.items()}:
                return
        except ValueError:
            pass
    staging = final.with_name(final.name + ".incomplete")
    if staging.exists():
        shutil.rmtree(staging)
    for rel, (source, _) in sorted(expected.items()):
        target = staging / rel
        target.parent.mkdir(parents=True, exist_ok=True)
        try:
            os.link(source, target)
        except OSError:
            shutil.copyfile(source, target)
    staging.mkdir(parents=True, exist_ok=True)
    write_release_manifest(staging, config.package.dataset_name, config.fit.body_model, sorted(subjects), sorted(keys))
    if final.exists():
        old = final.with_name(final.name + ".old")
        if old.exists():
            shutil.rmtree(old)
        os.replace(final, old)
        os.replace(staging, final)
        shutil.rmtree(old)
    else:
        os.replace(staging, final)
