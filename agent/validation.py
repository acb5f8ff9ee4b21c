"""One way to say why a file (an agent config, a fault plan) does not validate: a line per
problem, ``<file>: <field path>: <why> (got <value>)``."""

from __future__ import annotations

from pydantic import ValidationError


def format_errors(where: str, err: ValidationError) -> str:
    """``err``'s problems as lines naming ``where`` and each field (``a.b[0].c``)."""
    lines = []
    for e in err.errors():
        loc = ""
        for part in e["loc"]:
            loc += f"[{part}]" if isinstance(part, int) else (f".{part}" if loc else str(part))
        msg = e["msg"].removeprefix("Value error, ")
        if e["type"] == "extra_forbidden":
            msg = "unknown field (misspelt?)"
        elif e["type"] == "missing":
            msg = "required field is missing"
        elif not isinstance(e.get("input"), dict | list):
            msg += f" (got {e.get('input')!r})"
        lines.append(f"{where}: {loc or '(top level)'}: {msg}")
    return "\n".join(lines)
