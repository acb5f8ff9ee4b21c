"""The house rules that code can check: the wire contract imports nothing of the agent."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def _imports(path: Path) -> set[str]:
    out = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            out.add(node.module)
    return out


def test_no_module_of_protocol_imports_agent():
    bad = {str(p.relative_to(ROOT)): sorted(m for m in _imports(p) if m.split(".")[0] in
                                            ("agent", "gcs_master"))
           for p in sorted((ROOT / "protocol").rglob("*.py"))}
    assert {k: v for k, v in bad.items() if v} == {}
    # and importing the whole package loads nothing of the agent
    code = ("import sys, pkgutil, importlib, protocol\n"
            "[importlib.import_module(m.name) for m in pkgutil.walk_packages("
            "protocol.__path__, 'protocol.')]\n"
            "print(sorted(m for m in sys.modules if m.split('.')[0] in ('agent', 'gcs_master')))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         cwd=ROOT, check=True)
    assert out.stdout.strip() == "[]", out.stdout


def test_the_runtime_knows_nothing_of_the_demo_and_the_report_nothing_of_the_run():
    runtime = {str(p.relative_to(ROOT)): sorted(m for m in _imports(p)
                                                if m.startswith("agent.demo"))
               for p in sorted((ROOT / "agent" / "runtime").rglob("*.py"))}
    assert {k: v for k, v in runtime.items() if v} == {}
    assert not any(m.startswith("agent.demo.demo")
                   for m in _imports(ROOT / "agent" / "demo" / "report.py"))


#: "no module over about 500 lines" (docs/DESIGN.md): a module past this has two jobs
MAX_MODULE_LINES = 520


def test_no_module_of_the_package_is_much_over_500_lines():
    sizes = {str(p.relative_to(ROOT)): len(p.read_text().splitlines())
             for room in ("protocol", "agent", "gcs_master") for p in (ROOT / room).rglob("*.py")}
    assert {k: n for k, n in sizes.items() if n > MAX_MODULE_LINES} == {}
