"""Envelopes signed by their sender (Ed25519) and opened against the fleet roster. No I/O.

* :class:`Signer` - one agent's private key; ``envelope.encode(..., signer=signer)``.
* :class:`Verifier` - the ``verifier`` hook of ``envelope.decode``: the sender must be in the
  roster, the envelope signed, the signature made by the sender's key. ``source`` says which
  keys count: ``live`` (a live sample) and ``resync`` (a resync reply) take the current key of
  an active member only; ``stored`` (one's own store, replayed at start) also takes retired
  keys and revoked members (what was accepted before stays).
* :class:`FleetGate` - everything a receiver checks, in the order that costs an attacker most
  and the receiver least: decode the head, look the sender up, verify the signature, validate
  the body, agree with the key (``protocol.envelope``), authorise (``agent.security.policy``),
  and for live samples the replay window. Every failure is a :class:`DecodeError` with a reason
  (``unsigned``, ``unknown-sender``, ``revoked``, ``signature``, ``unauthorised``, ``replay``,
  and the decoder's own), so the caller's one reject path counts them all.

A roster update (:meth:`FleetGate.update`) takes effect on the next envelope: a revoked sender's
next message is refused, a rotated key verifies at once.

The Ed25519 primitives are libsodium's (PyNaCl), about twice as fast as OpenSSL's on the
per-envelope path (measured: ``magicmap bench security``); the keys and signatures are the same
RFC 8032 Ed25519 either way (keys are made and stored through ``cryptography``), and without
PyNaCl installed the OpenSSL ones (``cryptography``) are used.
"""

from __future__ import annotations

from collections import OrderedDict
from typing import Literal

from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives.asymmetric.ed25519 import (
    Ed25519PrivateKey,
    Ed25519PublicKey,
)
from cryptography.hazmat.primitives.serialization import (
    Encoding,
    NoEncryption,
    PrivateFormat,
    PublicFormat,
)

from agent.security.policy import authorise
from agent.security.roster import Roster, accept_update
from protocol import envelope, keys
from protocol.envelope import Envelope, ReplayGuard
from protocol.errors import DecodeError

Source = Literal["live", "resync", "stored"]
#: how many verified frame signatures a verifier remembers (one per frame, of any sender)
FRAMES_REMEMBERED = 256
FRAME_DOMAIN = envelope.frame_signing_bytes("", b"").removesuffix(b"\0")

try:  # libsodium's Ed25519: the same signatures, about twice as fast as OpenSSL's here
    from nacl.bindings import crypto_sign, crypto_sign_open, crypto_sign_seed_keypair
    from nacl.exceptions import BadSignatureError as _BadNaclSignature

    BACKEND = "libsodium"
except ImportError:  # pragma: no cover - PyNaCl is a dependency; OpenSSL still works
    crypto_sign = crypto_sign_open = crypto_sign_seed_keypair = None
    BACKEND = "openssl"


def _sign_fn(key: Ed25519PrivateKey, backend: str):
    """``data -> 64-byte signature`` with ``key``, by ``backend``."""
    if backend == "openssl" or crypto_sign is None:
        return key.sign
    seed = key.private_bytes(Encoding.Raw, PrivateFormat.Raw, NoEncryption())
    _, secret = crypto_sign_seed_keypair(seed)
    return lambda data: crypto_sign(data, secret)[:64]


def _verify_fn(public: bytes, backend: str):
    """``(sig, data) -> bool``: does ``sig`` verify ``data`` under raw public key ``public``."""
    if backend == "openssl" or crypto_sign_open is None:
        pub = Ed25519PublicKey.from_public_bytes(public)

        def verify(sig: bytes, data: bytes) -> bool:
            try:
                pub.verify(sig, data)
                return True
            except InvalidSignature:
                return False
        return verify
    Ed25519PublicKey.from_public_bytes(public)  # a malformed key fails here, as before

    def verify(sig: bytes, data: bytes) -> bool:
        try:
            crypto_sign_open(sig + data, public)
            return True
        except _BadNaclSignature:
            return False
    return verify


class Signer:
    """Signs as ``agent`` with its Ed25519 private key (callable: bytes -> 64-byte signature).
    ``backend``: ``libsodium`` (default when installed) or ``openssl``."""

    def __init__(self, agent: str, key: Ed25519PrivateKey, backend: str = BACKEND) -> None:
        self.agent = keys.check_name(agent, "agent")
        self._key = key
        self.public = key.public_key().public_bytes(Encoding.Raw, PublicFormat.Raw)
        self.backend = backend
        self._sign = _sign_fn(key, backend)

    def __call__(self, data: bytes) -> bytes:
        return self._sign(data)


class Verifier:
    """``envelope.decode``'s verifier for one roster and one kind of source."""

    def __init__(self, roster: Roster, source: Source = "live", backend: str = BACKEND) -> None:
        self.roster = roster
        self.source = source
        self._keys: dict[str, tuple] = {}  # sender -> its keys' verify functions (parsed once)
        for m in roster.members.values():
            if source == "stored":
                raw = (m.key, *m.retired)
            elif m.revoked:
                continue
            else:
                raw = (m.key,)
            self._keys[m.id] = tuple(_verify_fn(k, backend) for k in raw)
        # frames verified already: the other envelopes of a frame cost no Ed25519 verify
        self._frames: OrderedDict[tuple[str, bytes, bytes], None] = OrderedDict()

    def __call__(self, sender: str, kind: str, data: bytes, sig: bytes | None,
                 key_expr: str | None) -> None:
        pubs = self._keys.get(sender)
        if pubs is None:
            m = self.roster.member(sender)
            if m is not None and m.revoked:
                raise DecodeError("revoked", f"{sender!r} was revoked (roster version "
                                  f"{self.roster.version})", key_expr)
            raise DecodeError("unknown-sender", f"{sender!r} is not in the fleet roster "
                              f"(version {self.roster.version})", key_expr)
        if sig is None:
            raise DecodeError("unsigned", f"{kind} from {sender!r} carries no signature",
                              key_expr)
        frame = data.startswith(FRAME_DOMAIN)
        if frame and (sender, sig, data) in self._frames:
            self._frames.move_to_end((sender, sig, data))
            return
        for verify in pubs:
            if verify(sig, data):
                if frame:
                    self._frames[(sender, sig, data)] = None
                    if len(self._frames) > FRAMES_REMEMBERED:
                        self._frames.popitem(last=False)
                return
        raise DecodeError("signature", f"{kind} claims to be from {sender!r} but is not "
                          "signed by its key", key_expr)


class FleetGate:
    """Opens envelopes for one agent: verified against the roster, authorised, replay-checked.

    Not thread-safe (the agent's asyncio thread only)."""

    def __init__(self, roster: Roster, replay_window: int = 1024,
                 backend: str = BACKEND) -> None:
        self.guard = ReplayGuard(window=replay_window,
                                 max_senders=max(64, 2 * len(roster.members)))
        self.backend = backend
        self._set(roster)

    def _set(self, roster: Roster) -> None:
        self.roster = roster
        self._verifiers = {s: Verifier(roster, s, self.backend)
                           for s in ("live", "resync", "stored")}

    def update(self, roster: Roster) -> Roster:
        """Replace the roster by a newer one (``roster.accept_update`` rules, RosterError)."""
        self._set(accept_update(self.roster, roster))
        return self.roster

    def open(self, data: bytes, key_expr: str, source: Source = "live") -> Envelope:
        """The envelope, if authentic and allowed; else raise :class:`DecodeError`."""
        env = envelope.decode(data, key_expr=key_expr, verifier=self._verifiers[source])
        member = self.roster.member(env.sender)  # (the verifier found it)
        parsed = env.parsed if env.parsed is not None else keys.parse(key_expr)
        why = authorise(member.role if member else "?", env.sender, parsed, env.body)
        if why is not None:
            raise DecodeError("unauthorised", why, key_expr)
        if source == "live":
            self.guard.check(env)
        return env


__all__ = ["BACKEND", "FleetGate", "Signer", "Source", "Verifier"]
