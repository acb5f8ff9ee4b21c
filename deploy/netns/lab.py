"""A private network of Linux network namespaces: one per host, joined by a bridge namespace.

Why: a fleet's real failure modes (a radio out of range, a congested shared link) only show up
when agents talk over real sockets between hosts. Namespaces give each agent its own network
stack on one machine, and everything the lab creates lives *inside* namespaces it made:

* one namespace per host (``<prefix>-<host>``) with ``lo`` and ``eth0`` holding an address of a
  private /24 (default ``10.213.7.0/24``; host ``i`` gets ``.i+1``) and no route anywhere else;
* one bridge namespace (``<prefix>-br``) holding a Linux bridge ``br0`` with one veth port per
  host (``p<i>``); the bridge has no address, so nothing in the lab can reach the machine's own
  network or the outside;
* optionally a **shared rate cap**: every port's ingress is redirected (``tc`` ``u32`` +
  ``mirred``) through one IFB device with a ``tbf`` qdisc, so all hosts together share one
  bottleneck, like robots sharing one radio channel (the paper's 500 kbit/s for the whole
  mapping system); and/or a per-host uplink cap (``tbf`` on the host's ``eth0``);
* dropouts: ``link_down(host)`` / ``link_up(host)`` set the bridge-side port down/up (the host
  keeps its address and its processes, as a robot driving out of radio range does).

netem is not needed (and not available on these machines): latency and loss come from the cap.

Cleanup is unconditional: :meth:`NetnsLab.close` (context manager exit), an ``atexit`` hook, and
:func:`cleanup_leftovers` for labs of processes that died (the prefix embeds the creating pid, so
a leftover is recognisable and a live lab of another run is never touched). Processes started in a
lab's namespaces by :meth:`NetnsLab.popen` are ended by their pid before the namespaces go.

Needs root (``CAP_NET_ADMIN``) and iproute2; :func:`available` says whether this machine can.
Every command has a timeout; nothing here loops without a bound.
"""

from __future__ import annotations

import atexit
import ipaddress
import json
import os
import re
import secrets
import shutil
import signal
import subprocess
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

#: every lab's namespaces start with this, then ``-<pid>-<random>``
NAME_ROOT = "mmns"
DEFAULT_SUBNET = "10.213.7.0/24"
CMD_TIMEOUT_S = 10.0
_HOST_RE = re.compile(r"^[a-z0-9][a-z0-9_]{0,15}$")
_LAB_RE = re.compile(rf"^{NAME_ROOT}-(\d+)-([0-9a-f]+)-")


class NetnsError(RuntimeError):
    """A namespace command failed; the message holds the command and its stderr."""


def _run(argv: Sequence[str], timeout: float = CMD_TIMEOUT_S, check: bool = True,
         input_text: str | None = None) -> subprocess.CompletedProcess:
    try:
        res = subprocess.run(list(argv), capture_output=True, text=True, timeout=timeout,
                             input=input_text)
    except subprocess.TimeoutExpired as err:
        raise NetnsError(f"timed out after {timeout} s: {' '.join(argv)}") from err
    if check and res.returncode != 0:
        raise NetnsError(f"`{' '.join(argv)}` failed ({res.returncode}): {res.stderr.strip()}")
    return res


def available() -> tuple[bool, str]:
    """``(True, "")`` when this process can build a lab, else ``(False, why)``."""
    if os.geteuid() != 0:
        return False, "needs root (CAP_NET_ADMIN) to create network namespaces"
    for tool in ("ip", "tc"):
        if shutil.which(tool) is None:
            return False, f"`{tool}` (iproute2) is not installed"
    probe = f"{NAME_ROOT}-{os.getpid()}-probe{secrets.token_hex(2)}-x"
    try:
        _run(["ip", "netns", "add", probe], timeout=5)
    except (NetnsError, OSError) as err:
        return False, f"`ip netns add` does not work here: {err}"
    finally:
        _run(["ip", "netns", "del", probe], timeout=5, check=False)
    return True, ""


def list_namespaces() -> list[str]:
    res = _run(["ip", "-j", "netns", "list"], check=False)
    if res.returncode != 0 or not res.stdout.strip():
        return []
    return [e["name"] for e in json.loads(res.stdout)]


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _kill_namespace_pids(ns: str, grace_s: float = 2.0) -> int:
    """End every process inside ``ns`` (ours: only lab processes run there); returns count."""
    res = _run(["ip", "netns", "pids", ns], check=False)
    pids = [int(p) for p in res.stdout.split() if p.isdigit()]
    for pid in pids:
        try:
            os.kill(pid, signal.SIGTERM)
        except ProcessLookupError:
            pass
    deadline = time.monotonic() + grace_s
    while pids and time.monotonic() < deadline:
        pids = [p for p in pids if _pid_alive(p)]
        time.sleep(0.05)
    for pid in pids:
        try:
            os.kill(pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
    return len(pids)


def _delete_namespace(ns: str) -> None:
    _kill_namespace_pids(ns)
    _run(["ip", "netns", "del", ns], check=False)


def cleanup_leftovers(all_labs: bool = False) -> list[str]:
    """Delete namespaces of labs whose creating process is gone (``all_labs``: every lab's).

    Returns the names deleted. Only names of the form ``mmns-<pid>-<hex>-...`` are touched.
    """
    gone = []
    for ns in list_namespaces():
        m = _LAB_RE.match(ns)
        if m is None:
            continue
        if all_labs or not _pid_alive(int(m.group(1))):
            _delete_namespace(ns)
            gone.append(ns)
    return gone


@dataclass(frozen=True)
class Host:
    """One host of the lab: its namespace, address and the bridge port it hangs off."""

    name: str
    netns: str
    address: str
    port: str  # interface name of its veth end inside the bridge namespace


@dataclass
class _Proc:
    host: str
    popen: subprocess.Popen


class NamespaceLifecycle:
    """What every lab does with its namespaces: ``start`` builds (``_build``, the subclass's)
    and on any failure removes what was made; ``close`` ends the lab's processes
    (``_end_process``) and deletes every namespace it made, once; a started lab is closed at
    interpreter exit if nobody closed it. Needs ``_created``, ``_procs`` and ``_closed``."""

    _created: list[str]
    _procs: list
    _closed: bool

    def _build(self) -> None:
        raise NotImplementedError

    def _end_process(self, proc) -> None:
        raise NotImplementedError

    def start(self):
        """Create every namespace, link and qdisc; on any failure, remove what was made."""
        ok, why = available()
        if not ok:
            raise NetnsError(why)
        _LIVE.add(self)
        try:
            self._build()
        except BaseException:
            self.close()
            raise
        return self

    def _ns_add(self, ns: str) -> None:
        _run(["ip", "netns", "add", ns])
        self._created.append(ns)
        _run(["ip", "-n", ns, "link", "set", "lo", "up"])

    def close(self) -> None:
        """End the lab's processes, delete every namespace it made (and with them every link
        and qdisc)."""
        if self._closed:
            return
        self._closed = True
        for p in self._procs:
            self._end_process(p)
        self._procs.clear()
        for ns in reversed(self._created):
            _delete_namespace(ns)
        self._created.clear()
        _LIVE.discard(self)

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()


@dataclass(eq=False)
class NetnsLab(NamespaceLifecycle):
    """``with NetnsLab(["gcs", "r1", "r2"], shared_rate_kbit=500) as lab: ...``.

    ``shared_rate_kbit``: one cap for everything crossing the bridge (wall-clock kbit/s);
    ``host_rate_kbit``: a cap on each host's own uplink. Either may be changed later with
    :meth:`set_shared_rate` / :meth:`set_host_rate`. ``uncapped``: hosts whose traffic, to
    and from them, bypasses the shared cap (a test's observer is no part of the radio).
    """

    hosts: Sequence[str]
    subnet: str = DEFAULT_SUBNET
    shared_rate_kbit: float | None = None
    host_rate_kbit: float | None = None
    prefix: str = ""
    uncapped: Sequence[str] = ()
    _hosts: dict[str, Host] = field(default_factory=dict, init=False)
    _procs: list[_Proc] = field(default_factory=list, init=False)
    _created: list[str] = field(default_factory=list, init=False)
    _closed: bool = field(default=False, init=False)

    def __post_init__(self) -> None:
        names = list(self.hosts)
        if not names:
            raise ValueError("a lab needs at least one host")
        if len(set(names)) != len(names):
            raise ValueError(f"host names must be distinct: {names}")
        for n in names:
            if not _HOST_RE.match(n):
                raise ValueError(f"host name {n!r}: 1-16 of a-z 0-9 _ (it becomes a namespace "
                                 "name)")
        net = ipaddress.ip_network(self.subnet)
        if not net.is_private or net.version != 4 or net.prefixlen > 30:
            raise ValueError(f"subnet {self.subnet} must be a private IPv4 network")
        if len(names) > net.num_addresses - 2:
            raise ValueError(f"{len(names)} hosts do not fit in {self.subnet}")
        if not self.prefix:
            self.prefix = f"{NAME_ROOT}-{os.getpid()}-{secrets.token_hex(3)}"
        elif not _LAB_RE.match(self.prefix + "-"):
            raise ValueError(f"prefix must look like {NAME_ROOT}-<pid>-<hex>")
        hosts_iter = net.hosts()
        self._net = net
        for i, n in enumerate(names):
            self._hosts[n] = Host(n, f"{self.prefix}-{n}", str(next(hosts_iter)), f"p{i}")
        self.bridge_ns = f"{self.prefix}-br"

    # --- lifecycle --------------------------------------------------------------------------

    def _build(self) -> None:
        br = self.bridge_ns
        self._ns_add(br)
        _run(["ip", "-n", br, "link", "add", "br0", "type", "bridge"])
        _run(["ip", "-n", br, "link", "set", "br0", "up"])
        for h in self._hosts.values():
            self._ns_add(h.netns)
            # Created inside the bridge namespace with its peer placed straight into the host's:
            # no interface ever appears in the machine's own namespace.
            _run(["ip", "-n", br, "link", "add", h.port, "type", "veth", "peer", "name",
                  "eth0", "netns", h.netns])
            _run(["ip", "-n", br, "link", "set", h.port, "master", "br0"])
            _run(["ip", "-n", br, "link", "set", h.port, "up"])
            _run(["ip", "-n", h.netns, "addr", "add", f"{h.address}/{self._net.prefixlen}",
                  "dev", "eth0"])
            _run(["ip", "-n", h.netns, "link", "set", "eth0", "up"])
        if self.shared_rate_kbit is not None:
            self._install_shared_cap(self.shared_rate_kbit)
        if self.host_rate_kbit is not None:
            for h in self._hosts.values():
                self._tbf(h.netns, "eth0", self.host_rate_kbit, "add")

    def _end_process(self, proc: _Proc) -> None:
        _end(proc.popen)

    # --- hosts and processes ----------------------------------------------------------------

    def host(self, name: str) -> Host:
        try:
            return self._hosts[name]
        except KeyError:
            raise KeyError(f"no host {name!r} in this lab (has {list(self._hosts)})") from None

    def address(self, name: str) -> str:
        return self.host(name).address

    def names(self) -> list[str]:
        return list(self._hosts)

    def exec_argv(self, name: str, argv: Sequence[str]) -> list[str]:
        """``argv`` prefixed to run inside host ``name``'s namespace."""
        return ["ip", "netns", "exec", self.host(name).netns, *argv]

    def popen(self, name: str, argv: Sequence[str], **kwargs) -> subprocess.Popen:
        """Start ``argv`` inside host ``name``; the lab ends it (by pid) when it closes."""
        self._require_open()
        kwargs.setdefault("start_new_session", True)
        p = subprocess.Popen(self.exec_argv(name, argv), **kwargs)
        self._procs.append(_Proc(name, p))
        return p

    def run(self, name: str, argv: Sequence[str], timeout: float = CMD_TIMEOUT_S,
            check: bool = True) -> subprocess.CompletedProcess:
        self._require_open()
        return _run(self.exec_argv(name, argv), timeout=timeout, check=check)

    def _require_open(self) -> None:
        if self._closed or not self._created:
            raise NetnsError("the lab is not started (use `with NetnsLab(...) as lab`)")

    # --- faults -----------------------------------------------------------------------------

    def link_down(self, name: str) -> None:
        """Cut host ``name`` off the bridge (its processes keep running, packets go nowhere)."""
        self._require_open()
        _run(["ip", "-n", self.bridge_ns, "link", "set", self.host(name).port, "down"])

    def link_up(self, name: str) -> None:
        self._require_open()
        _run(["ip", "-n", self.bridge_ns, "link", "set", self.host(name).port, "up"])

    def link_is_up(self, name: str) -> bool:
        res = _run(["ip", "-j", "-n", self.bridge_ns, "link", "show", self.host(name).port])
        return "UP" in json.loads(res.stdout)[0].get("flags", [])

    # --- rate caps --------------------------------------------------------------------------

    @staticmethod
    def _tbf(ns: str, dev: str, kbit: float, verb: str) -> None:
        if not kbit > 0:
            raise ValueError(f"rate must be positive, got {kbit} kbit/s")
        rate_bytes = kbit * 1000.0 / 8.0
        # Burst: 20 ms of traffic but at least a few full frames (tbf needs >= one MTU);
        # queue: about half a second, so a saturated link delays rather than drops at once.
        burst = max(int(rate_bytes * 0.02), 4 * 1514)
        limit = max(int(rate_bytes * 0.5), 2 * burst)
        _run(["ip", "netns", "exec", ns, "tc", "qdisc", verb, "dev", dev, "root", "tbf",
              "rate", f"{kbit:.3f}kbit", "burst", str(burst), "limit", str(limit)])

    def _install_shared_cap(self, kbit: float) -> None:
        br = self.bridge_ns
        _run(["ip", "-n", br, "link", "add", "ifb0", "type", "ifb"])
        _run(["ip", "-n", br, "link", "set", "ifb0", "up"])
        self._tbf(br, "ifb0", kbit, "add")
        free = [self.host(n).address for n in self.uncapped]
        for h in self._hosts.values():
            if h.name in self.uncapped:
                continue  # what it sends is not capped
            tc = ["ip", "netns", "exec", br, "tc"]
            _run([*tc, "qdisc", "add", "dev", h.port, "handle", "ffff:", "ingress"])
            for addr in free:  # nor what is sent to it (checked first: pref 1)
                _run([*tc, "filter", "add", "dev", h.port, "parent", "ffff:", "pref", "1",
                      "protocol", "ip", "u32", "match", "ip", "dst", f"{addr}/32",
                      "flowid", "ffff:1"])
            _run([*tc, "filter", "add", "dev", h.port, "parent", "ffff:", "pref", "2",
                  "protocol", "all", "u32", "match", "u32", "0", "0", "action", "mirred",
                  "egress", "redirect", "dev", "ifb0"])
        self.shared_rate_kbit = kbit

    def set_shared_rate(self, kbit: float) -> None:
        """Change (or install) the cap all hosts share."""
        self._require_open()
        if self.shared_rate_kbit is None:
            self._install_shared_cap(kbit)
        else:
            self._tbf(self.bridge_ns, "ifb0", kbit, "change")
            self.shared_rate_kbit = kbit

    def set_host_rate(self, name: str, kbit: float) -> None:
        self._require_open()
        verb = "change" if self.host_rate_kbit is not None else "replace"
        self._tbf(self.host(name).netns, "eth0", kbit, verb)

    # --- counters ---------------------------------------------------------------------------

    def shared_cap_stats(self) -> dict[str, int]:
        """Bytes/packets the shared cap passed and dropped (``tc -s`` of the IFB's tbf)."""
        res = _run(["ip", "netns", "exec", self.bridge_ns, "tc", "-s", "-j", "qdisc", "show",
                    "dev", "ifb0"])
        q = json.loads(res.stdout)[0]
        return {"bytes": int(q.get("bytes", 0)), "packets": int(q.get("packets", 0)),
                "drops": int(q.get("drops", 0)), "overlimits": int(q.get("overlimits", 0))}

    def host_bytes(self, name: str) -> dict[str, int]:
        """Bytes host ``name`` sent and received on ``eth0``."""
        res = _run(["ip", "-s", "-j", "-n", self.host(name).netns, "link", "show", "eth0"])
        st = json.loads(res.stdout)[0]["stats64"]
        return {"tx_bytes": int(st["tx"]["bytes"]), "rx_bytes": int(st["rx"]["bytes"])}

    def processes(self) -> list[tuple[str, subprocess.Popen]]:
        return [(p.host, p.popen) for p in self._procs]


def _end(p: subprocess.Popen, grace_s: float = 3.0) -> None:
    """SIGTERM, then SIGKILL after ``grace_s``: the process we started, by its pid."""
    if p.poll() is not None:
        return
    try:
        p.send_signal(signal.SIGTERM)
        p.wait(grace_s)
    except subprocess.TimeoutExpired:
        p.kill()
        try:
            p.wait(grace_s)
        except subprocess.TimeoutExpired:
            pass
    except ProcessLookupError:
        pass


#: labs started and not yet closed (strong references: a forgotten lab is still cleaned up)
_LIVE: set[NamespaceLifecycle] = set()


@atexit.register
def _close_all() -> None:
    for lab in list(_LIVE):
        try:
            lab.close()
        except Exception:  # noqa: BLE001 - best effort at interpreter exit, keep going
            pass


def repo_root() -> Path:
    return Path(__file__).resolve().parents[2]
