"""``magicmap doctor`` reports this installation truthfully and fails when something required
is missing."""

from __future__ import annotations

import json

from agent.cli import main
from agent.commands import doctor


def test_doctor_reports_a_complete_install(capsys):
    assert main(["doctor"]) == 0
    out = capsys.readouterr().out
    for name in ("eclipse-zenoh", "wgpu", "numpy", "scipy", "pydantic", "msgpack", "zstandard"):
        assert name in out
    assert "GPU adapter:" in out and "Vulkan ICDs:" in out
    assert "protocol self-check: ok" in out
    assert "venv complete: yes" in out


def test_doctor_json_names_versions_and_adapter(capsys):
    assert main(["doctor", "--json"]) == 0
    r = json.loads(capsys.readouterr().out)
    deps = {d["name"]: d for d in r["dependencies"] if d["extra"] is None}
    import numpy
    import wgpu

    assert deps["numpy"]["version"] == numpy.__version__ and deps["numpy"]["ok"]
    assert deps["wgpu"]["version"] == wgpu.__version__
    assert deps["eclipse-zenoh"]["module"] == "zenoh"
    assert r["required_ok"] and r["protocol"]["ok"]
    assert all(p["ok"] for p in r["packages"])
    assert set(r["gpu"]) >= {"available"}


def test_doctor_fails_when_a_requirement_is_missing(monkeypatch, capsys):
    real = doctor.metadata.requires

    def with_missing(dist):
        return [*real(dist), "no-such-package-for-doctor>=1.0"]

    monkeypatch.setattr(doctor.metadata, "requires", with_missing)
    assert main(["doctor"]) == 1
    out = capsys.readouterr().out
    assert "no-such-package-for-doctor" in out and "MISSING (not installed)" in out
    assert "venv complete: no" in out
