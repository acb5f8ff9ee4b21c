"""The file readers fed from outside, fuzzed like the decoder: the PGM and YAML of a
map_server pair, and the TOML of host configs and fault plans. Whatever the bytes, each
returns a value or raises its one error type with a message; none loops, recurses without
bound or raises anything else.

Seeds are real files (a map_server pair the builder wrote, deploy/small/r1.toml,
deploy/faults/dropout.toml), cut at every length and bit-flipped, besides raw garbage."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from agent.config import ConfigError, load_config
from agent.mapbuilder.builder.global_map import GlobalMap
from agent.mapbuilder.builder.outputs import parse_pgm, read_map_server, write_map_server
from agent.transport.faults import FaultConfigError, load_fault_plan

ROOT = Path(__file__).resolve().parents[2]
FUZZ = settings(deadline=None, suppress_health_check=list(HealthCheck), print_blob=True)


def _pair(tmp: Path) -> tuple[bytes, bytes]:
    r = np.full((7, 9), 128, np.uint8)
    r[2:4, 3:6] = 250
    r[5, :] = 0
    g = GlobalMap(r=r, g=np.zeros_like(r), b=np.zeros_like(r), origin=(1.5, -2.0),
                  resolution=0.1)
    pgm, yaml = write_map_server(g, tmp / "m")
    return pgm.read_bytes(), yaml.read_bytes()


SEED_PGM, SEED_YAML = _pair(Path(__import__("tempfile").mkdtemp()))
SEED_CONFIG = (ROOT / "deploy/small/r1.toml").read_bytes()
SEED_FAULTS = (ROOT / "deploy/faults/dropout.toml").read_bytes()


def _pgm_ok(data: bytes) -> None:
    try:
        pix = parse_pgm(data)
    except ValueError as err:
        assert str(err).startswith("PGM:"), err
        return
    assert pix.dtype == np.uint8 and pix.ndim == 2 and pix.size <= len(data)


def test_pgm_every_truncation_and_bit_flip():
    assert parse_pgm(SEED_PGM).shape == (7, 9)
    for cut in range(len(SEED_PGM)):
        _pgm_ok(SEED_PGM[:cut])  # the old reader looped forever on a cut header
    for i in range(len(SEED_PGM)):
        for bit in (0, 5):
            buf = bytearray(SEED_PGM)
            buf[i] ^= 1 << bit
            _pgm_ok(bytes(buf))


@settings(FUZZ, max_examples=1500)
@given(data=st.binary(max_size=300), prefix=st.sampled_from([b"", b"P5", b"P5\n", b"P5 7 ",
                                                             b"P5\n# x\n9 7\n255"]))
def test_pgm_garbage(data, prefix):
    _pgm_ok(prefix + data)


@settings(FUZZ, max_examples=600)
@given(text=st.text(max_size=200), line=st.integers(0, 8), cut=st.integers(0, 400))
def test_map_yaml(tmp_path_factory, text, line, cut):
    d = tmp_path_factory.mktemp("y")
    (d / "m.pgm").write_bytes(SEED_PGM)
    lines = SEED_YAML.decode().splitlines()
    lines.insert(min(line, len(lines)), text)
    body = "\n".join(lines).encode("utf-8", "surrogatepass")[:cut or None]
    (d / "m.yaml").write_bytes(body)
    try:
        data, meta = read_map_server(d / "m.yaml")
    except (ValueError, OSError):
        return
    assert data.dtype == np.int8 and set(np.unique(data)) <= {-1, 0, 100}


def _config_ok(tmp: Path, data: bytes) -> None:
    p = tmp / "host.toml"
    p.write_bytes(data)
    try:
        load_config(p)
    except ConfigError as err:
        assert str(err), err


def _faults_ok(tmp: Path, data: bytes) -> None:
    p = tmp / "faults.toml"
    p.write_bytes(data)
    try:
        load_fault_plan(p)
    except FaultConfigError as err:
        assert str(err), err


def test_toml_truncations_and_bit_flips(tmp_path):
    for seed, check in ((SEED_CONFIG, _config_ok), (SEED_FAULTS, _faults_ok)):
        for cut in range(0, len(seed), 7):
            check(tmp_path, seed[:cut])
        for i in range(0, len(seed), 3):
            buf = bytearray(seed)
            buf[i] ^= 0x80 if i % 2 else 0x04
            check(tmp_path, bytes(buf))
    for check in (_config_ok, _faults_ok):
        check(tmp_path, b"a = " + b"[" * 100_000)  # nesting deeper than any recursion limit
        check(tmp_path, b"a = 1\n" * 300_000)  # over the size bound


@settings(FUZZ, max_examples=600)
@given(data=st.binary(max_size=300), which=st.booleans(), at=st.integers(0, 2000))
def test_toml_garbage(tmp_path_factory, data, which, at):
    seed = SEED_CONFIG if which else SEED_FAULTS
    at = min(at, len(seed))
    blob = seed[:at] + data + seed[at:]
    tmp = tmp_path_factory.mktemp("t")
    (_config_ok if which else _faults_ok)(tmp, blob)
