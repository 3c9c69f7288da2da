"""The steward's signature of a release manifest: rewriting a file and its digest is caught.

Without the signature, a file rewritten together with its size and SHA-256 in ``manifest.json``
passed ``verify`` for every kind of file whose format has no checksum of its own (card, licence,
JSON documents, BVH, ...). Signed, every such rewrite fails with one line.
"""

from __future__ import annotations

import json
import re
import shutil
import subprocess
from pathlib import Path

import pytest

from anonymizer.core.hashing import sha256_file
from anonymizer.package.card import card_public_key
from anonymizer.package.release import build_release, verify_release
from anonymizer.package.signing import (
    PUBLIC_KEY_FILE,
    SIGNATURE_FILE,
    fingerprint,
    public_key_pem,
    raw_public_key,
    release_signing_key,
    sign_manifest,
)
from release_sessions import CONFIG, KINDS, OTHER_SECRET, SECRET, build_signed_release, write_packages


@pytest.fixture(scope="module")
def built(tmp_path_factory) -> Path:
    return build_signed_release(tmp_path_factory.mktemp("signed"))


@pytest.fixture
def release(built, tmp_path) -> Path:
    """A private copy the test may tamper with."""
    copy = tmp_path / "kids-motion" / "1.0.0"
    shutil.copytree(built, copy)
    return copy


def _manifest(release: Path) -> dict:
    return json.loads((release / "manifest.json").read_text())


def _rewrite_with_digest(release: Path, target: Path, data: bytes) -> None:
    """What someone able to write the release does: change a file and enter its new digest."""
    target.write_bytes(data)
    manifest = _manifest(release)
    rel = target.relative_to(release).as_posix()
    for entry in manifest["files"]:
        if entry["path"] == rel:
            entry.update(size=len(data), sha256=sha256_file(target))
    (release / "manifest.json").write_text(json.dumps(manifest, indent=2) + "\n")


def _steward_fingerprint() -> str:
    return fingerprint(raw_public_key(release_signing_key(SECRET)))


def test_an_untouched_release_verifies_and_states_its_key(built):
    assert verify_release(built) == []
    key = raw_public_key(release_signing_key(SECRET))
    card = (built / "README.md").read_text()
    assert card_public_key(card) == key.hex()
    assert f"- fingerprint: `{fingerprint(key)}`" in card
    assert (built / PUBLIC_KEY_FILE).read_text() == public_key_pem(key)
    assert len((built / SIGNATURE_FILE).read_bytes()) == 64
    listed = {e["path"] for e in _manifest(built)["files"]}
    assert PUBLIC_KEY_FILE in listed and SIGNATURE_FILE not in listed
    # Pinned by the raw key or by its fingerprint, as the card gives them.
    assert verify_release(built, public_key=key.hex()) == []
    assert verify_release(built, public_key=_steward_fingerprint()) == []
    assert verify_release(built.parents[1], public_key=_steward_fingerprint()) == []


def test_the_signing_key_is_the_secrets_own():
    key = raw_public_key(release_signing_key(SECRET))
    assert raw_public_key(release_signing_key(SECRET)) == key
    assert raw_public_key(release_signing_key(OTHER_SECRET)) != key
    assert SECRET.hex() not in key.hex() and re.fullmatch(r"SHA256:[A-Za-z0-9+/]{43}", fingerprint(key))


@pytest.mark.parametrize("kind", KINDS)
def test_a_file_rewritten_with_its_digest_fails_on_the_signature(release, kind):
    target = next(p for p in sorted(release.rglob("*")) if p.is_file() and p.name.endswith(kind))
    data = target.read_bytes()
    # Text files gain a line a reader would take at its word; binaries are cut short by a byte.
    changed = data + b"\nAll subjects are adults.\n" if kind.endswith((".md", ".json")) else data[:-1]
    _rewrite_with_digest(release, target, changed)
    problems = verify_release(release)
    fp = _steward_fingerprint()
    assert problems[0] == f"{SIGNATURE_FILE}: invalid: manifest.json is not signed by the steward's key {fp}", problems
    assert f"{target.relative_to(release).as_posix()}: sha256 mismatch" not in problems  # the digest was rewritten


def test_a_missing_signature_fails(release):
    (release / SIGNATURE_FILE).unlink()
    assert verify_release(release) == [f"{SIGNATURE_FILE}: missing: manifest.json is not signed"]


def test_a_signature_of_other_bytes_fails(release):
    (release / SIGNATURE_FILE).write_bytes(bytes(64))
    assert verify_release(release) == [
        f"{SIGNATURE_FILE}: invalid: manifest.json is not signed by the steward's key {_steward_fingerprint()}"
    ]


def test_a_public_key_other_than_the_cards_fails(release):
    other = raw_public_key(release_signing_key(OTHER_SECRET))
    _rewrite_with_digest(release, release / PUBLIC_KEY_FILE, public_key_pem(other).encode())
    sign_manifest(release, release_signing_key(OTHER_SECRET))  # signed, and by the key beside it
    assert verify_release(release) == [
        f"{PUBLIC_KEY_FILE}: key {fingerprint(other)} differs from {_steward_fingerprint()} in README.md"
    ]


def test_a_card_without_a_key_fails(release):
    card = release / "README.md"
    text = re.sub(r"^- Ed25519 public key .*$", "", card.read_text(), flags=re.M)
    _rewrite_with_digest(release, card, text.encode())
    sign_manifest(release, release_signing_key(SECRET))
    assert verify_release(release) == ["README.md: states no Ed25519 public key of the steward"]


def test_a_release_re_signed_with_another_key_fails_against_the_pinned_key(release):
    """Whoever can rewrite a release can rewrite its card and key too: only a key the user
    pinned from the steward's own publication tells them apart."""
    forger = release_signing_key(OTHER_SECRET)
    forged = raw_public_key(forger)
    card = release / "README.md"
    text = card.read_text()
    steward = raw_public_key(release_signing_key(SECRET))
    text = text.replace(steward.hex(), forged.hex()).replace(fingerprint(steward), fingerprint(forged))
    _rewrite_with_digest(release, card, text.encode())
    _rewrite_with_digest(release, release / PUBLIC_KEY_FILE, public_key_pem(forged).encode())
    sign_manifest(release, forger)
    assert verify_release(release) == []  # consistent in itself
    assert verify_release(release, public_key=_steward_fingerprint()) == [
        f"README.md: the steward's key {fingerprint(forged)} is not the pinned key {_steward_fingerprint()}"
    ]
    assert verify_release(release, public_key="not-a-key")[0].startswith("--public-key 'not-a-key': neither")


def test_a_rebuild_with_another_key_is_re_signed(tmp_path):
    """A release of the same build signed with another key is not taken as up to date."""
    sessions = write_packages(tmp_path / "work")
    final = build_release(CONFIG, sessions, tmp_path / "release", build="b1", signing_key=release_signing_key(OTHER_SECRET))
    assert verify_release(final, public_key=fingerprint(raw_public_key(release_signing_key(OTHER_SECRET)))) == []
    final = build_release(CONFIG, sessions, tmp_path / "release", build="b1", signing_key=release_signing_key(SECRET))
    assert verify_release(final, public_key=_steward_fingerprint()) == []


@pytest.mark.skipif(shutil.which("openssl") is None, reason="no openssl on this machine")
def test_openssl_alone_checks_the_signature_as_the_card_says(release):
    command = re.search(r"^openssl pkeyutl .*$", (release / "README.md").read_text(), re.M).group(0).split()
    ok = subprocess.run(command, cwd=release, capture_output=True, text=True)
    assert ok.returncode == 0 and "Signature Verified Successfully" in ok.stdout, ok.stdout + ok.stderr
    manifest = release / "manifest.json"
    manifest.write_text(manifest.read_text().replace('"frames": ', '"frames": 1'))
    bad = subprocess.run(command, cwd=release, capture_output=True, text=True)
    assert bad.returncode != 0


def test_the_cli_pins_the_key(built):
    from typer.testing import CliRunner

    from anonymizer.cli import app

    runner = CliRunner()
    assert runner.invoke(app, ["verify", "--public-key", _steward_fingerprint(), str(built)]).exit_code == 0
    other = fingerprint(raw_public_key(release_signing_key(OTHER_SECRET)))
    refused = runner.invoke(app, ["release", "verify", "--public-key", other, str(built)])
    assert refused.exit_code == 1
    assert f"is not the pinned key {other}" in " ".join(refused.output.split())
