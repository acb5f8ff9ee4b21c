"""docs/BENCHMARKS.md holds only what `make bench` writes: one section per benchmark, each
recorded with default arguments, and nothing edited by hand."""

from __future__ import annotations

import re
from pathlib import Path

from agent.cli import main as cli_main
from agent.commands.bench import available
from benchmarks import common

ROOT = Path(__file__).resolve().parents[2]
SECTIONS = ROOT / "docs" / "benchmarks"


def _sections() -> dict[str, str]:
    return {p.stem: p.read_text() for p in sorted(SECTIONS.glob("*.md"))}


def test_every_section_is_a_benchmark_recorded_with_default_arguments():
    names = set(available(ROOT))
    sections = _sections()
    assert sections, "no recorded sections"
    for name, text in sections.items():
        assert name in names, f"docs/benchmarks/{name}.md has no benchmarks/bench_{name}.py"
        assert text.startswith(f"## {name}\n"), f"{name}: section heading is not '## {name}'"
        commands = re.findall(r"^Command: `([^`]*)`", text, flags=re.M)
        assert commands == [f"magicmap bench {name}"], (
            f"{name}: recorded by {commands}, not by `magicmap bench {name}` (make bench)")


def test_benchmarks_md_is_exactly_the_sections():
    expected = common.HEADER + "".join("\n" + t for t in _sections().values())
    assert (ROOT / "docs" / "BENCHMARKS.md").read_text() == expected, (
        "docs/BENCHMARKS.md differs from its sections: regenerate it, never edit it by hand")


def test_record_refuses_non_default_arguments(capsys):
    before = {p: p.stat().st_mtime_ns for p in SECTIONS.glob("*.md")}
    assert cli_main(["bench", "sim", "--record", "--duration", "1"]) == 2
    assert "default arguments" in capsys.readouterr().err
    assert {p: p.stat().st_mtime_ns for p in SECTIONS.glob("*.md")} == before


def test_a_recorded_section_names_the_numeric_libraries(tmp_path):
    from importlib import metadata

    (tmp_path / "docs").mkdir()
    path = common.record(tmp_path, "probe", "| a |\n", "magicmap bench probe")
    text = path.read_text()
    line = next(x for x in text.splitlines() if x.startswith("Libraries: "))
    for name in ("numpy", "scipy", "wgpu"):
        assert f"{name} {metadata.version(name)}" in line, line
    assert (tmp_path / "docs" / "BENCHMARKS.md").read_text().endswith(text)
