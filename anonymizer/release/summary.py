"""What a release holds, at a glance, before loading any frame (``anonymizer release info``)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from anonymizer.release.layout import CLIPS_DIR, CROISSANT_FILE, LICENSE_FILE, VIDEO_FILE


def release_info(release) -> dict[str, Any]:
    """Subjects, sessions, frames, formats, gate, shape mitigation and licence of a release,
    from its manifest and subject documents (JSON-able; no frame is read)."""
    manifest = release.manifest
    sessions = release.sessions
    formats = sorted({fmt for s in sessions for fmt in s.formats})
    if any((release.path / CLIPS_DIR / s.session_id / VIDEO_FILE).is_file() for s in sessions):
        formats.append("video")
    ages = [s.document.age_years for s in sessions if s.document.age_years is not None]
    mitigation = manifest.shape_mitigation
    licence_file = release.path / LICENSE_FILE
    return {
        "dataset": manifest.dataset,
        "version": manifest.version,
        "path": str(release.path),
        "license": manifest.license,
        "license_file": LICENSE_FILE if licence_file.is_file() else None,
        "body_model": manifest.body_model,
        "subjects": len(manifest.subjects),
        "sessions": len(sessions),
        "frames": manifest.frames,
        "seconds": round(sum(s.n_frames / s.fps for s in sessions), 3),
        "fps": sorted({s.fps for s in sessions}),
        "age_years": [round(min(ages), 1), round(max(ages), 1)] if ages else None,
        "formats": ["parquet", *formats],
        "coordinate_frame": sessions[0].coordinate_frame if sessions else None,
        "gate": {
            "overrides": list(manifest.gate.get("overrides", [])),
            "reason": manifest.gate.get("reason"),
            "waived": dict(manifest.gate.get("waived", {})),
        },
        "shape_mitigation": mitigation.get("mitigation") if mitigation else "not recorded",
        "shape_mitigation_config": mitigation,
        "files": len(manifest.files),
        "bytes": sum(int(f.get("size", 0)) for f in manifest.files),
        "signed": (release.path / "manifest.sig").is_file(),
        "date_published": _date_published(release.path / CROISSANT_FILE),
        "per_subject": {
            sid: {"sessions": len(subject.sessions), "frames": sum(s.n_frames for s in subject.sessions.values())}
            for sid, subject in release.subjects.items()
        },
    }


def _date_published(croissant: Path) -> str | None:
    """The Croissant metadata's ``datePublished`` (its date part), None where it states none."""
    try:
        stated = json.loads(croissant.read_text(encoding="utf-8")).get("datePublished")
    except (OSError, ValueError, AttributeError):
        return None
    return str(stated)[:10] if stated else None


def info_lines(info: dict[str, Any]) -> list[str]:
    """The summary as lines for a terminal."""
    gate = info["gate"]
    waived = "; ".join(f"{s}: {', '.join(c)}" for s, c in sorted(gate["waived"].items())) or "none"
    ages = f"{info['age_years'][0]:g}-{info['age_years'][1]:g} years" if info["age_years"] else "not estimated"
    return [
        f"{info['dataset']} {info['version']}  ({info['path']})",
        f"  subjects {info['subjects']}, sessions {info['sessions']}, frames {info['frames']:,} "
        f"({info['seconds']:.1f} s at {', '.join(f'{f:g}' for f in info['fps'])} fps), ages {ages}",
        f"  body model {info['body_model']}; formats {', '.join(info['formats'])}",
        f"  coordinates: {info['coordinate_frame']}",
        f"  shape mitigation: {info['shape_mitigation']}",
        f"  gate: overrides {', '.join(gate['overrides']) or 'none'}; waived {waived}"
        + (f" (reason: {gate['reason']})" if gate["reason"] else ""),
        f"  licence: {info['license']}" + (f" (terms in {info['license_file']})" if info["license_file"] else ""),
        f"  {info['files']} files, {info['bytes'] / 1e6:.1f} MB, " + ("signed (manifest.sig)" if info["signed"] else "NOT signed")
        + f"; published {info['date_published'] or '(no date stated)'}",
    ]
