"""Who holds a TCP port: so that "Address already in use" can name the agent in the way.

Linux only (``/proc``): the listening socket's inode from ``/proc/net/tcp{,6}`` (of this
process's network namespace), then the process whose file descriptors include that socket.
Another user's processes are only visible to root; such a port is reported as held by an
unknown process. Bounded: at most :data:`MAX_PROCS` processes are looked at.
"""

from __future__ import annotations

import errno
import os
import re
import socket
from dataclasses import dataclass
from pathlib import Path

PROC = Path("/proc")
MAX_PROCS = 20_000
LISTEN = "0A"  # TCP state in /proc/net/tcp
_ENDPOINT = re.compile(r"^(?:tcp|tls)/(?P<host>\[[^\]]+\]|[^:/]+):(?P<port>\d{1,5})$")


@dataclass(frozen=True)
class PortHolder:
    """A listening TCP port and, when visible, the process holding it."""

    port: int
    pid: int | None
    cmdline: str

    def describe(self) -> str:
        if self.pid is None:
            return f"port {self.port} is held by a process this user cannot see"
        config = config_of(self.cmdline)
        what = f"agent config {config}" if config else self.cmdline or "?"
        return f"port {self.port} is held by pid {self.pid} ({what}; command: {self.cmdline})"


def endpoint_port(endpoint: str) -> tuple[str, int] | None:
    """``(host, port)`` of a ``tcp/`` or ``tls/`` locator (``tcp/127.0.0.1:7447``), else None."""
    m = _ENDPOINT.match(endpoint.split("#", 1)[0].split("?", 1)[0])
    if not m:
        return None
    return m["host"].strip("[]"), int(m["port"])


def config_of(cmdline: str) -> str | None:
    """The ``--config FILE`` of an agent's command line, if it has one."""
    parts = cmdline.split()
    for i, p in enumerate(parts):
        if p == "--config" and i + 1 < len(parts):
            return parts[i + 1]
        if p.startswith("--config="):
            return p.split("=", 1)[1]
    return None


def _listening_inodes(port: int) -> list[int]:
    inodes = []
    for name in ("tcp", "tcp6"):
        try:
            lines = (PROC / "net" / name).read_text().splitlines()[1:]
        except OSError:
            continue
        for line in lines:
            f = line.split()
            if len(f) < 10 or f[3] != LISTEN:
                continue
            if int(f[1].rsplit(":", 1)[1], 16) == port:
                inodes.append(int(f[9]))
    return inodes


def _pid_of_socket(inodes: set[int]) -> int | None:
    targets = {f"socket:[{i}]" for i in inodes}
    for n, d in enumerate(PROC.iterdir()):
        if n >= MAX_PROCS:
            break
        if not d.name.isdigit():
            continue
        try:
            for fd in (d / "fd").iterdir():
                if os.readlink(fd) in targets:
                    return int(d.name)
        except OSError:  # gone, or not ours to read
            continue
    return None


def _cmdline(pid: int) -> str:
    try:
        raw = (PROC / str(pid) / "cmdline").read_bytes()[:4096]
    except OSError:
        return ""
    return " ".join(p.decode(errors="replace") for p in raw.split(b"\0") if p)


def holder(port: int) -> PortHolder | None:
    """The holder of listening TCP ``port``, or None when nothing listens on it."""
    inodes = set(_listening_inodes(port))
    if not inodes:
        return None
    pid = _pid_of_socket(inodes)
    return PortHolder(port, pid, _cmdline(pid) if pid is not None else "")


def bindable(host: str, port: int) -> bool:
    """Could a listener bind ``host:port`` now? (Checked by binding and closing at once.)"""
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    with socket.socket(family, socket.SOCK_STREAM) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # as Zenoh's listeners do
        try:
            s.bind((host, port))
        except OSError as exc:
            if exc.errno == errno.EADDRINUSE:
                return False
            raise
    return True


def busy_endpoints(endpoints: list[str]) -> list[tuple[str, PortHolder | None]]:
    """The listen ``endpoints`` that cannot be bound now, each with its holder when known."""
    out = []
    for ep in endpoints:
        hp = endpoint_port(ep)
        if hp is None or hp[1] == 0:
            continue
        host, port = hp
        try:
            free = bindable(host, port)
        except OSError:  # an address this host does not have: not ours to judge here
            continue
        if not free:
            out.append((ep, holder(port)))
    return out
