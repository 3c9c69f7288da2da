"""Pseudonyms keyed by the steward's secret, and the steward's private map back to sources.

Clip ids are an HMAC-SHA256 of the source's content digest, subject ids an HMAC of the clip id and
track. Without the secret nobody can recompute them from a source; with it, the steward can. The
secret and source names never reach an output: only the private map holds them, in a folder the
steward names outside the output tree, so a child can later be found and withdrawn.
"""

from __future__ import annotations

import hashlib
import hmac
import json
import os
from pathlib import Path

from anonymizer.core.errors import ConfigError, PrivacyError
from anonymizer.core.sealing import sealed

SECRET_ENV = "ANONYMIZER_SECRET"
_MIN_SECRET_BYTES = 16


def load_secret(key_file: str | Path | None = None) -> bytes:
    """The steward secret from a key file, else from ``$ANONYMIZER_SECRET``."""
    if key_file is not None:
        path = Path(key_file)
        try:
            secret = path.read_bytes().strip()
        except OSError as exc:
            raise ConfigError(f"cannot read the steward key file ({exc.strerror})", path) from exc
        source = str(path)
    else:
        value = os.environ.get(SECRET_ENV)
        if not value:
            raise ConfigError(
                f"no steward secret: pass --key-file FILE or set ${SECRET_ENV}"
            )
        secret = value.strip().encode("utf-8")
        source = f"${SECRET_ENV}"
    if len(secret) < _MIN_SECRET_BYTES:
        raise ConfigError(f"the steward secret must be at least {_MIN_SECRET_BYTES} bytes", source)
    return secret


def _hmac_hex(secret: bytes, message: str) -> str:
    return hmac.new(secret, message.encode("utf-8"), hashlib.sha256).hexdigest()


def clip_pseudonym(secret: bytes, content_sha256: str) -> str:
    return "c" + _hmac_hex(secret, "clip:" + content_sha256)[:15]


def subject_pseudonym(secret: bytes, clip_id: str, track_id: int) -> str:
    return "s" + _hmac_hex(secret, f"subject:{clip_id}:{track_id}")[:15]


def roster_subject_pseudonym(secret: bytes, label: str) -> str:
    """The pseudonym of a roster subject the steward confirmed: the same in every clip, so one
    child's sessions land under one pseudonym."""
    return "s" + _hmac_hex(secret, f"roster-subject:{label}")[:15]


def ensure_outside(private_dir: Path, out_dir: Path) -> None:
    """Refuse a private folder inside the output tree (or the output inside it)."""
    private = private_dir.resolve()
    out = out_dir.resolve()
    if private == out or out in private.parents or private in out.parents:
        raise PrivacyError(
            f"the private folder {private_dir} must lie outside the output folder {out_dir}"
        )


class PrivateMap:
    """The steward's map from pseudonyms back to sources, kept outside every output."""

    def __init__(self, private_dir: str | Path):
        self.path = Path(private_dir) / "pseudonym-map.json"

    def load(self) -> dict[str, dict]:
        if not self.path.is_file():
            return {"clips": {}, "subjects": {}}
        return json.loads(self.path.read_text(encoding="utf-8"))

    def update(self, clips: dict[str, str], subjects: dict[str, list[dict]]) -> None:
        """Merge clip id -> source path and subject id -> [{clip, track, roster label}] and save.

        A roster subject appears in several clips under one pseudonym: its entries accumulate.
        """
        data = self.load()
        data["clips"].update(clips)
        for subject_id, entries in subjects.items():
            known = data["subjects"].setdefault(subject_id, [])
            for entry in entries:
                if entry not in known:
                    known.append(entry)
        with sealed(self.path) as staging:
            staging.write_text(json.dumps(data, indent=2, sort_keys=True) + "\n", encoding="utf-8")
            os.chmod(staging, 0o600)
