"""No byte string makes the decoder raise anything but DecodeError (and never "internal").

Over 10,000 generated cases: raw garbage, truncations and bit flips of real envelopes of every
kind (signed and open, a delta grid among them), bodies with one field replaced by an
arbitrary msgpack value, and envelopes with arbitrary header values. A case may decode only
if its body passed validation.
"""

from __future__ import annotations

import dataclasses

import msgpack
import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from protocol import MODELS, REASONS, DecodeError, decode, encode, keys, trinary_ctx
from protocol.examples import example_keyed, example_submap
from protocol.grid_delta import make_delta
from protocol.messages import SubmapGrid

FLEET_KEY = b"fuzzing-fleet-key-0123456789"


def delta_example() -> tuple[str, SubmapGrid]:
    """A delta grid (``base`` set, frames against an earlier revision): its validation checks
    the frames' declared sizes without decoding them, a path the full grids do not take."""
    new = example_submap()
    old = dataclasses.replace(new, revision=new.revision - 1,
                              occupancy=np.where(new.occupancy == 250, 128, new.occupancy))
    delta = make_delta(SubmapGrid.from_submap(new), old, 3)
    return keys.submap_grid("f", new.id.robot, new.id.seq), delta


def ctx_example() -> tuple[str, SubmapGrid]:
    """A ``trinary-ctx`` grid (cells sorted by context): its decoder draws cells per context."""
    sm = example_submap()
    occ = np.where(sm.occupancy == 250, 255, sm.occupancy)
    occ = np.where((occ != 0) & (occ != 255), 128, occ).astype(np.uint8)
    grid = SubmapGrid(**{**SubmapGrid.from_submap(sm).model_dump(), "packing": "trinary-ctx",
                         "occupancy": trinary_ctx.encode(occ, 3)})
    return keys.submap_grid("f", sm.id.robot, sm.id.seq), grid


KEYED = [*example_keyed("f"), delta_example(), ctx_example()]
KEY_EXPRS = [k for k, _ in KEYED] + [None, "magicmap/f/robots/*/pose", "nonsense"]
# (key_expr, fleet key used to sign or None, wire bytes)
SEEDS = [(k, fk, encode(m, "r1", 9, 4.5, key=fk)) for k, m in KEYED for fk in (None, FLEET_KEY)]
FUZZ = settings(deadline=None, suppress_health_check=list(HealthCheck), print_blob=True)


def decode_or_reject(data: bytes, key_expr: str | None, key: bytes | None):
    """Decode; a rejection must be a DecodeError with a known, non-internal reason."""
    try:
        env = decode(data, key_expr, key=key)
    except DecodeError as exc:
        assert exc.reason in REASONS and exc.reason != "internal", exc
        return None
    assert isinstance(env.body, MODELS[env.kind])
    return env


@settings(FUZZ, max_examples=3500)
@given(data=st.binary(max_size=600), key_expr=st.sampled_from(KEY_EXPRS),
       signed=st.booleans())
def test_garbage(data, key_expr, signed):
    assert decode_or_reject(data, key_expr, FLEET_KEY if signed else None) is None


@settings(FUZZ, max_examples=1500)
@given(seed=st.sampled_from(SEEDS), cut=st.integers(min_value=0, max_value=10**6))
def test_truncated(seed, cut):
    key_expr, fleet_key, data = seed
    cut %= len(data)  # every proper prefix, the empty one included
    assert decode_or_reject(data[:cut], key_expr, fleet_key) is None


def test_every_prefix_of_every_seed():
    for key_expr, fleet_key, data in SEEDS:
        for cut in range(0, len(data), max(1, len(data) // 97)):
            assert decode_or_reject(data[:cut], key_expr, fleet_key) is None


@settings(FUZZ, max_examples=3500)
@given(seed=st.sampled_from(SEEDS), flips=st.binary(min_size=3, max_size=24))
def test_bit_flipped(seed, flips):
    """1 to 8 bit flips; each 3 bytes of ``flips`` name one bit (a binary draw is several
    times cheaper for Hypothesis than a list of integers)."""
    key_expr, fleet_key, data = seed
    buf = bytearray(data)
    for i in range(0, len(flips) - 2, 3):
        bit = int.from_bytes(flips[i:i + 3], "little")
        buf[(bit // 8) % len(buf)] ^= 1 << (bit % 8)
    env = decode_or_reject(bytes(buf), key_expr, fleet_key)
    if fleet_key is not None and bytes(buf) != data:
        assert env is None, "a changed signed envelope must never verify"


scalars = (st.none() | st.booleans() | st.integers(min_value=-(2**63), max_value=2**64 - 1)
           | st.floats() | st.text(max_size=12) | st.binary(max_size=24))
# Flat rather than st.recursive: nesting two levels deep reaches every shape the models accept
# (tuples of tuples for the information matrix, maps for digests) at a fraction of the cost.
msgpack_values = (scalars | st.lists(scalars, max_size=3).map(tuple)
                  | st.lists(st.lists(scalars, max_size=3).map(tuple), max_size=3).map(tuple)
                  | st.dictionaries(st.text(max_size=6), scalars, max_size=3))


@settings(FUZZ, max_examples=1000)
@given(seed=st.sampled_from(KEYED), data=st.data(), value=msgpack_values,
       action=st.sampled_from(["replace", "delete", "add"]), sign=st.booleans())
def test_mutated_bodies(seed, data, value, action, sign):
    key_expr, msg = seed
    body = msg.model_dump()
    field = data.draw(st.sampled_from(sorted(body)))
    if action == "replace":
        body[field] = value
    elif action == "delete":
        del body[field]
    else:
        body[field + "_x"] = value
    fleet_key = FLEET_KEY if sign else None
    raw = signed_envelope(msg.KIND, msgpack.packb(body), fleet_key)
    decode_or_reject(raw, key_expr, fleet_key)


@settings(FUZZ, max_examples=1000)
@given(field=st.sampled_from(list("vksntbh") + ["x"]), value=msgpack_values,
       seed=st.sampled_from(SEEDS), drop=st.booleans())
def test_arbitrary_headers(field, value, seed, drop):
    outer = msgpack.unpackb(seed[2])
    if drop:
        outer.pop(field, None)
    else:
        outer[field] = value
    raw = msgpack.packb(outer)
    decode_or_reject(raw, None, None)
    decode_or_reject(raw, seed[0], FLEET_KEY)


def signed_envelope(kind: str, body: bytes, fleet_key: bytes | None) -> bytes:
    """An envelope around arbitrary body bytes, with a valid tag when a key is given, so that
    the fuzzed body reaches schema validation instead of stopping at the signature."""
    from protocol.envelope import _tag

    head = [1, kind, "r1", 3, 1.0]
    outer = dict(zip("vksnt", head, strict=True)) | {"b": body}
    if fleet_key is not None:
        outer["h"] = _tag(fleet_key, head, body)
    return msgpack.packb(outer)
