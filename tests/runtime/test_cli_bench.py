"""The bench command takes its own flags before or after the benchmark name."""

import json

from agent.cli import main


def test_unknown_benchmark_is_a_clear_error(capsys):
    assert main(["bench", "no-such-bench"]) == 2
    assert "no benchmark 'no-such-bench'" in capsys.readouterr().err


def test_json_flag_after_the_name_is_ours(tmp_path, monkeypatch, capsys):
    import agent.commands.bench as bench

    (tmp_path / "benchmarks").mkdir()
    (tmp_path / "benchmarks" / "__init__.py").write_text("")
    (tmp_path / "benchmarks" / "common.py").write_text(
        "def json_default(o):\n    raise TypeError\n")
    (tmp_path / "benchmarks" / "bench_tiny.py").write_text(
        "def run(argv):\n    return {'argv': argv}\n\n"
        "def markdown(r):\n    return 'md'\n")
    monkeypatch.setattr(bench, "_benchmarks_root", lambda: tmp_path)
    monkeypatch.syspath_prepend(str(tmp_path))
    import sys
    for name in [m for m in sys.modules if m == "benchmarks" or m.startswith("benchmarks.")]:
        monkeypatch.delitem(sys.modules, name)
    assert main(["bench", "tiny", "--json", "--size", "3"]) == 0
    assert json.loads(capsys.readouterr().out) == {"argv": ["--size", "3"]}
