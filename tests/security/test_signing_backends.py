"""The two Ed25519 backends (libsodium via PyNaCl, the default; OpenSSL via cryptography) make
and check the same signatures: an envelope signed by either opens under the other, and a
flipped bit, a wrong key or a truncated signature is refused by both."""

from __future__ import annotations

import pytest
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

from agent.security import signing
from agent.security.signing import Signer, _verify_fn

BACKENDS = ("libsodium", "openssl")


def test_libsodium_is_the_default_backend():
    assert signing.BACKEND == "libsodium"  # PyNaCl is a dependency


@pytest.mark.parametrize("signer_backend", BACKENDS)
@pytest.mark.parametrize("verifier_backend", BACKENDS)
def test_backends_agree(signer_backend: str, verifier_backend: str):
    key, other = Ed25519PrivateKey.generate(), Ed25519PrivateKey.generate()
    s = Signer("r1", key, backend=signer_backend)
    data = b"magicmap-envelope-ed25519\0" + bytes(range(256)) * 3
    sig = s(data)
    assert sig == key.sign(data)  # Ed25519 is deterministic: the same bytes from both
    verify = _verify_fn(s.public, verifier_backend)
    assert verify(sig, data)
    bad = bytearray(data)
    bad[40] ^= 1
    assert not verify(sig, bytes(bad))
    assert not verify(sig[:63] + bytes([sig[63] ^ 0x80]), data)
    assert not verify(Signer("r2", other, backend=signer_backend)(data), data)
    assert not verify(b"\0" * 64, data)
    assert not verify(sig[:32], data)
