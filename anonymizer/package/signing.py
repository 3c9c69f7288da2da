"""The data steward's signature of a release manifest: Ed25519, with a key derived from the secret.

A manifest lists every file of a release with its SHA-256, so whoever can rewrite a file can
rewrite its digest too: the digests alone prove only that nothing was damaged by accident. The
signature proves the manifest is the steward's. Next to ``manifest.json`` a release holds::

    manifest.sig   the Ed25519 signature of manifest.json's exact bytes (64 bytes, raw)
    manifest.pub   the steward's public key (PEM, SubjectPublicKeyInfo); listed in the manifest

and the dataset card states the same public key (raw, hex) and its fingerprint, so anyone can
check a download with OpenSSL alone::

    openssl pkeyutl -verify -pubin -inkey manifest.pub -rawin -in manifest.json -sigfile manifest.sig

A copy of the release can be re-signed with another key, card and all: what a user trusts is the
fingerprint the steward publishes elsewhere, pinned with ``anonymizer verify --public-key``.

The signing key is derived from the steward secret (the one that keys the pseudonyms) with
HKDF-SHA256 under an info string of its own, so no other key file has to be kept, reruns sign
with the same key and, Ed25519 signatures being deterministic, give the same bytes. The public
key reveals nothing of the secret or the pseudonym keys.
"""

from __future__ import annotations

import base64
import hashlib
import re
from pathlib import Path

from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey, Ed25519PublicKey
from cryptography.hazmat.primitives.kdf.hkdf import HKDF

from anonymizer.core.artifacts import MANIFEST_NAME
from anonymizer.core.sealing import write_bytes_sealed

SIGNATURE_FILE = "manifest.sig"
PUBLIC_KEY_FILE = "manifest.pub"
SIGNATURE_BYTES = 64
# Distinct from every HMAC message of core.pseudonym: the signing key is independent of them.
_KEY_INFO = b"anonymizer release-manifest signing key, ed25519, v1"
_HEX_KEY = re.compile(r"[0-9a-f]{64}")
_FINGERPRINT = re.compile(r"SHA256:[A-Za-z0-9+/]{43}")


def release_signing_key(secret: bytes) -> Ed25519PrivateKey:
    """The steward's release-signing key: HKDF-SHA256 of the steward secret, no salt."""
    seed = HKDF(algorithm=hashes.SHA256(), length=32, salt=None, info=_KEY_INFO).derive(secret)
    return Ed25519PrivateKey.from_private_bytes(seed)


def raw_public_key(key: Ed25519PrivateKey | Ed25519PublicKey) -> bytes:
    """The 32 bytes of a key's public half."""
    public = key.public_key() if isinstance(key, Ed25519PrivateKey) else key
    return public.public_bytes(serialization.Encoding.Raw, serialization.PublicFormat.Raw)


def fingerprint(raw: bytes) -> str:
    """``SHA256:`` and the unpadded base64 of the raw public key's SHA-256, as OpenSSH writes it."""
    return "SHA256:" + base64.b64encode(hashlib.sha256(raw).digest()).decode("ascii").rstrip("=")


def public_key_pem(raw: bytes) -> str:
    public = Ed25519PublicKey.from_public_bytes(raw)
    return public.public_bytes(serialization.Encoding.PEM, serialization.PublicFormat.SubjectPublicKeyInfo).decode("ascii")


def _read_pem(path: Path) -> bytes | str:
    """The raw key a PEM file holds, or why there is none."""
    try:
        public = serialization.load_pem_public_key(path.read_bytes())
    except FileNotFoundError:
        return "missing"
    except (OSError, ValueError) as exc:
        return f"not a PEM public key ({exc})"
    if not isinstance(public, Ed25519PublicKey):
        return "not an Ed25519 public key"
    return raw_public_key(public)


def sign_manifest(release: Path, key: Ed25519PrivateKey) -> Path:
    """Write ``manifest.sig``: the signature of ``manifest.json``'s bytes (written last)."""
    signature = key.sign((release / MANIFEST_NAME).read_bytes())
    target = release / SIGNATURE_FILE
    write_bytes_sealed(target, signature)
    return target


def signed_by(release: Path, raw: bytes) -> bool:
    """Whether ``manifest.sig`` is a valid signature of ``manifest.json`` under the key ``raw``."""
    try:
        signature = (release / SIGNATURE_FILE).read_bytes()
        Ed25519PublicKey.from_public_bytes(raw).verify(signature, (release / MANIFEST_NAME).read_bytes())
    except (OSError, ValueError, InvalidSignature):
        return False
    return True


def pin_problem(pinned: str) -> str | None:
    """Why ``pinned`` is neither a raw public key (64 hex digits) nor a fingerprint; None if it is one."""
    if _HEX_KEY.fullmatch(pinned.strip().lower()) or _FINGERPRINT.fullmatch(pinned.strip()):
        return None
    return f"--public-key {pinned!r}: neither an Ed25519 public key (64 hex digits) nor a SHA256: fingerprint"


def _matches(raw: bytes, pinned: str) -> bool:
    pinned = pinned.strip()
    return pinned.lower() == raw.hex() or pinned == fingerprint(raw)


def signature_problems(release: Path, card_key: str | None, card_name: str, pinned: str | None = None) -> list[str]:
    """The first problem with the release's signature, as one line; empty when it holds.

    ``card_key`` is the raw public key (hex) the dataset card ``card_name`` states, None when it
    states none. The signature must verify under that key, ``manifest.pub`` must hold the same key
    and, with ``pinned`` (a raw key in hex or a fingerprint), the key must be the pinned one.
    """
    if pinned is not None and (problem := pin_problem(pinned)):
        return [problem]
    if not (release / SIGNATURE_FILE).is_file():
        return [f"{SIGNATURE_FILE}: missing: {MANIFEST_NAME} is not signed"]
    if card_key is None or not _HEX_KEY.fullmatch(card_key):
        return [f"{card_name}: states no Ed25519 public key of the steward"]
    raw = bytes.fromhex(card_key)
    if pinned is not None and not _matches(raw, pinned):
        return [f"{card_name}: the steward's key {fingerprint(raw)} is not the pinned key {pinned.strip()}"]
    adjacent = _read_pem(release / PUBLIC_KEY_FILE)
    if isinstance(adjacent, str):
        return [f"{PUBLIC_KEY_FILE}: {adjacent}"]
    if adjacent != raw:
        return [f"{PUBLIC_KEY_FILE}: key {fingerprint(adjacent)} differs from {fingerprint(raw)} in {card_name}"]
    if not signed_by(release, raw):
        return [f"{SIGNATURE_FILE}: invalid: {MANIFEST_NAME} is not signed by the steward's key {fingerprint(raw)}"]
    return []
