"""``magicmap doctor``: is this installation complete, and what will the agent run on?

Prints the Python and venv in use, every dependency of the ``magicmap`` distribution with its
installed version and whether it imports, the Vulkan ICDs present, the GPU adapter the agent
will use (or that it will take the NumPy paths), and a self-check that this build encodes and
decodes every protocol message. Exits 1 when something *required* is missing (a core dependency,
the protocol self-check, or with ``--require-gpu`` an adapter); missing test/bench extras are
reported but only make ``make test`` / ``make bench`` impossible, not the agent.
"""

from __future__ import annotations

import argparse
import importlib
import importlib.metadata as metadata
import json
import os
import re
import sqlite3
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

DISTRIBUTION = "magicmap"
_ICD_DIRS = ("/etc/vulkan/icd.d", "/usr/local/share/vulkan/icd.d", "/usr/share/vulkan/icd.d")


@dataclass
class Dependency:
    name: str
    spec: str  # the requirement as declared, e.g. "numpy>=1.26"
    extra: str | None  # None for a core dependency, else the extra naming it ("test", "bench")
    module: str | None
    version: str | None = None
    ok: bool = False
    error: str | None = None


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("doctor", help="check the installation: dependencies, Vulkan, GPU adapter")
    p.add_argument("--json", action="store_true", help="print the report as one JSON object")
    p.add_argument("--require-gpu", action="store_true",
                   help="exit 1 when no GPU adapter is usable (default: NumPy paths are fine)")
    p.set_defaults(func=run)


# --- checks -----------------------------------------------------------------------------------

_REQ_RE = re.compile(r"^\s*([A-Za-z0-9][A-Za-z0-9._\-]*)")
_EXTRA_RE = re.compile(r"""extra\s*==\s*["']([^"']+)["']""")


def _module_names() -> dict[str, list[str]]:
    """distribution name (normalised) -> top-level modules it installs."""
    out: dict[str, list[str]] = {}
    for module, dists in metadata.packages_distributions().items():
        for d in dists:
            out.setdefault(_norm(d), []).append(module)
    return out


def _norm(name: str) -> str:
    return re.sub(r"[-_.]+", "-", name).lower()


def _pick_module(dist: str, modules: list[str]) -> str | None:
    """The module to import for ``dist``: the one named like it, else the first public one."""
    if not modules:
        return None
    for m in modules:
        if _norm(m) == _norm(dist):
            return m
    public = sorted(m for m in modules if not m.startswith("_"))
    return public[0] if public else None


def dependencies() -> list[Dependency]:
    """Every requirement of the ``magicmap`` distribution, checked by version and import."""
    try:
        requires = metadata.requires(DISTRIBUTION) or []
    except metadata.PackageNotFoundError:
        return [Dependency(DISTRIBUTION, DISTRIBUTION, None, None,
                           error="magicmap itself is not installed (run make test or "
                                 "pip install -e '.[test,bench]')")]
    modules = _module_names()
    seen: set[tuple[str, str | None]] = set()
    deps: list[Dependency] = []
    for req in requires:
        spec, _, marker = req.partition(";")
        m = _REQ_RE.match(spec)
        if m is None:
            continue
        name = m.group(1)
        extra_m = _EXTRA_RE.search(marker)
        extra = extra_m.group(1) if extra_m else None
        if (_norm(name), extra) in seen:
            continue
        seen.add((_norm(name), extra))
        dep = Dependency(name, spec.strip(), extra, _pick_module(name, modules.get(_norm(name),
                                                                                   [])))
        try:
            dep.version = metadata.version(name)
        except metadata.PackageNotFoundError:
            dep.error = "not installed"
            deps.append(dep)
            continue
        if dep.module is None:
            dep.ok = True  # installed, ships no importable module (a tool such as ruff)
        else:
            try:
                importlib.import_module(dep.module)
                dep.ok = True
            except Exception as exc:  # noqa: BLE001 - any import failure is what we report
                dep.error = f"import {dep.module} failed: {type(exc).__name__}: {exc}"[:200]
        deps.append(dep)
    return deps


def vulkan_icds() -> list[dict[str, str]]:
    """The Vulkan ICD manifests the loader will see (``VK_ICD_FILENAMES`` /
    ``VK_DRIVER_FILES`` when set, else the standard directories)."""
    env = os.environ.get("VK_DRIVER_FILES") or os.environ.get("VK_ICD_FILENAMES")
    if env:
        files = [Path(p) for p in env.split(os.pathsep) if p]
    else:
        dirs = list(_ICD_DIRS)
        for base in os.environ.get("XDG_DATA_DIRS", "").split(os.pathsep):
            if base:
                dirs.append(str(Path(base) / "vulkan" / "icd.d"))
        files = sorted({f for d in dirs if Path(d).is_dir() for f in Path(d).glob("*.json")})
    out = []
    for f in files:
        entry = {"manifest": str(f), "library": "?"}
        try:
            entry["library"] = str(json.loads(f.read_text())["ICD"]["library_path"])
        except (OSError, ValueError, KeyError, TypeError) as exc:
            entry["library"] = f"unreadable manifest ({type(exc).__name__})"
        if "lvp" in f.name or "lvp" in entry["library"]:
            entry["note"] = "lavapipe (Mesa CPU Vulkan)"
        out.append(entry)
    return out


def gpu_adapter() -> dict[str, Any]:
    """The adapter ``agent.gpu.get_context`` picks, or why there is none."""
    t0 = time.perf_counter()
    try:
        from agent.gpu import get_context

        ctx = get_context()
    except Exception as exc:  # noqa: BLE001 - a broken wgpu install is a finding, not a crash
        return {"available": False, "error": f"{type(exc).__name__}: {exc}"[:200]}
    seconds = round(time.perf_counter() - t0, 3)
    if ctx is None:
        why = "disabled by MAGICMAP_GPU" if os.environ.get("MAGICMAP_GPU") else "no adapter"
        return {"available": False, "error": f"{why}: the agent uses the NumPy paths"}
    info = {k: str(v) for k, v in ctx.adapter_info.items()}
    return {"available": True, "description": ctx.description, "is_cpu": ctx.is_cpu,
            "max_storage_binding": ctx.max_storage_binding, "info": info,
            "open_seconds": seconds}


PROJECT_PACKAGES = ("protocol", "agent", "gcs_master", "shaders")


def project_packages() -> list[dict[str, Any]]:
    """Where each of the project's own packages imports from. A package that imports as a
    namespace (no ``__file__``) means the editable install predates its ``__init__.py``: the
    console script then cannot see its contents until the package is reinstalled."""
    out = []
    for name in PROJECT_PACKAGES:
        entry: dict[str, Any] = {"name": name, "ok": False}
        try:
            mod = importlib.import_module(name)
        except Exception as exc:  # noqa: BLE001
            entry["error"] = f"{type(exc).__name__}: {exc}"[:200]
        else:
            where = getattr(mod, "__file__", None)
            if where is None:
                entry["error"] = ("imports as a namespace package: stale editable install; run "
                                  "'rm .venv/.installed-stamp && make venv'")
            else:
                entry.update(ok=True, path=str(Path(where).parent))
        out.append(entry)
    return out


def protocol_self_check() -> dict[str, Any]:
    """Encode, sign (Ed25519), verify and decode one message of every kind, keys included."""
    try:
        from cryptography.hazmat.primitives.asymmetric.ed25519 import (
            Ed25519PrivateKey,
            Ed25519PublicKey,
        )

        from agent.security.signing import Signer
        from protocol import DecodeError, decode, encode
        from protocol.examples import example_keyed

        signer = Signer("doctor", Ed25519PrivateKey.generate())
        public = Ed25519PublicKey.from_public_bytes(signer.public)

        def verifier(sender, kind, data, sig, key_expr):
            try:
                public.verify(sig or b"", data)
            except Exception:  # noqa: BLE001
                raise DecodeError("signature", "self-check signature failed", key_expr) from None

        n = 0
        for key, msg in example_keyed():
            env = decode(encode(msg, "doctor", n, 0.0, signer=signer), key, verifier=verifier)
            if env.body != msg:
                return {"ok": False, "error": f"{type(msg).__name__} changed in a round trip"}
            n += 1
        return {"ok": True, "messages": n}
    except Exception as exc:  # noqa: BLE001
        return {"ok": False, "error": f"{type(exc).__name__}: {exc}"[:300]}


def report() -> dict[str, Any]:
    try:
        version = metadata.version(DISTRIBUTION)
    except metadata.PackageNotFoundError:
        version = None
    deps = dependencies()
    packages = project_packages()
    gpu = gpu_adapter()
    return {
        "magicmap": version,
        "python": sys.version.split()[0],
        "executable": sys.executable,
        "venv": sys.prefix != sys.base_prefix,
        "sqlite": sqlite3.sqlite_version,
        "dependencies": [asdict(d) for d in deps],
        "packages": packages,
        "required_ok": all(d.ok for d in deps if d.extra is None)
        and all(p["ok"] for p in packages),
        "complete": all(d.ok for d in deps) and all(p["ok"] for p in packages),
        "vulkan_icds": vulkan_icds(),
        "gpu": gpu,
        "protocol": protocol_self_check(),
    }


# --- output -----------------------------------------------------------------------------------


def render(r: dict[str, Any]) -> str:
    lines = [f"magicmap {r['magicmap'] or '(not installed)'} on Python {r['python']} "
             f"({r['executable']}{', venv' if r['venv'] else ', NOT a venv'}), "
             f"SQLite {r['sqlite']}", ""]
    width = max((len(d["name"]) for d in r["dependencies"]), default=10)
    for group, title in ((None, "required"), ("test", "test extra"), ("bench", "bench extra")):
        deps = [d for d in r["dependencies"] if d["extra"] == group]
        if not deps:
            continue
        lines.append(f"{title}:")
        for d in deps:
            status = "ok" if d["ok"] else f"MISSING ({d['error']})"
            lines.append(f"  {d['name']:<{width}}  {d['version'] or '-':<12} {status}"
                         f"   [{d['spec']}]")
    lines.append("project packages:")
    for p in r["packages"]:
        lines.append(f"  {p['name']:<{width}}  " + (p["path"] if p["ok"] else
                                                     f"BROKEN ({p['error']})"))
    lines.append("")
    icds = r["vulkan_icds"]
    lines.append(f"Vulkan ICDs: {len(icds)}" + ("" if icds else
                 " (none: install mesa-vulkan-drivers for lavapipe; make test does it)"))
    for icd in icds:
        note = f"  <- {icd['note']}" if "note" in icd else ""
        lines.append(f"  {icd['manifest']} -> {icd['library']}{note}")
    gpu = r["gpu"]
    if gpu["available"]:
        kind = "CPU (software)" if gpu["is_cpu"] else "hardware"
        lines.append(f"GPU adapter: {gpu['description']} [{kind}], storage binding "
                     f"{gpu['max_storage_binding'] // 2**20} MiB, opened in "
                     f"{gpu['open_seconds']} s")
    else:
        lines.append(f"GPU adapter: none ({gpu['error']})")
    p = r["protocol"]
    lines.append("protocol self-check: " + (f"ok ({p['messages']} messages, signed)" if p["ok"]
                                             else f"FAILED ({p['error']})"))
    lines.append("")
    lines.append("venv complete: " + ("yes" if r["complete"] else
                 "no" + (" (required packages missing or broken)" if not r["required_ok"]
                         else " (extras missing: make test/bench will reinstall them)")))
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    r = report()
    print(json.dumps(r, indent=2) if args.json else render(r))
    failed = not r["required_ok"] or not r["protocol"]["ok"]
    if getattr(args, "require_gpu", False) and not r["gpu"]["available"]:
        failed = True
    return 1 if failed else 0
