"""A lab of several networks: one LAN per site, and a backbone joining the sites' routers.

Where :class:`~deploy.netns.lab.NetnsLab` is one bridge (one LAN), :class:`SitesLab` is the
deployment of README "Beyond one LAN": each site a private /24 on a bridge of its own
(``10.213.<20+i>.0/24`` for site ``i``), and a backbone /24 (``10.213.30.0/24``) on which
only the hosts listed as ``backbone`` (the Zenoh routers) also sit, with a second interface.
No host routes between networks: a robot reaches another site only through Zenoh routers.

Same rules as the one-LAN lab: namespaces named ``mmns-<pid>-<hex>-...`` (so
``python -m deploy.netns cleanup`` removes leftovers), addresses only inside them, every
command bounded in time, everything removed on close (context manager, ``atexit``).
``link_down(host, "backbone")`` cuts a router's link to the other sites (its site's LAN stays
up, as when the radio relay between two sites fails).
"""

from __future__ import annotations

import ipaddress
import os
import secrets
import subprocess
from collections.abc import Sequence
from dataclasses import dataclass, field

from deploy.netns import lab as _lab
from deploy.netns.lab import NAME_ROOT, NetnsError, _run

BACKBONE = "backbone"
SITE_NET = "10.213.{}.0/24"
FIRST_SITE_OCTET = 20
BACKBONE_NET = "10.213.30.0/24"


@dataclass
class _Segment:
    name: str
    netns: str  # the bridge's namespace
    net: ipaddress.IPv4Network
    ports: dict[str, str] = field(default_factory=dict)  # host -> port name on the bridge
    addresses: dict[str, str] = field(default_factory=dict)  # host -> its address here


@dataclass(eq=False)
class SitesLab(_lab.NamespaceLifecycle):
    """``with SitesLab({"a": ["router_a", "r1"], "g": ["router_g", "gcs"]},
    backbone=["router_a", "router_g"]) as lab: lab.address("r1")``."""

    sites: dict[str, Sequence[str]]
    backbone: Sequence[str] = ()
    prefix: str = ""
    _segments: dict[str, _Segment] = field(default_factory=dict, init=False)
    _host_site: dict[str, str] = field(default_factory=dict, init=False)
    _procs: list[subprocess.Popen] = field(default_factory=list, init=False)
    _created: list[str] = field(default_factory=list, init=False)
    _closed: bool = field(default=False, init=False)

    def __post_init__(self) -> None:
        if not self.sites or len(self.sites) > 10:
            raise ValueError("a sites lab has 1-10 sites")
        if not self.prefix:
            self.prefix = f"{NAME_ROOT}-{os.getpid()}-{secrets.token_hex(3)}"
        for i, (site, hosts) in enumerate(self.sites.items()):
            if not _lab._HOST_RE.match(site) or len(site) > 8:
                raise ValueError(f"site name {site!r}: 1-8 of a-z 0-9 _")
            seg = _Segment(site, f"{self.prefix}-s{i}",
                           ipaddress.ip_network(SITE_NET.format(FIRST_SITE_OCTET + i)))
            self._add_hosts(seg, hosts)
            self._segments[site] = seg
            for h in hosts:
                if h in self._host_site:
                    raise ValueError(f"host {h!r} is at two sites")
                self._host_site[h] = site
        stray = [h for h in self.backbone if h not in self._host_site]
        if stray:
            raise ValueError(f"backbone hosts {stray} belong to no site")
        if self.backbone:
            seg = _Segment(BACKBONE, f"{self.prefix}-bb", ipaddress.ip_network(BACKBONE_NET))
            self._add_hosts(seg, self.backbone)
            self._segments[BACKBONE] = seg

    @staticmethod
    def _add_hosts(seg: _Segment, hosts: Sequence[str]) -> None:
        addrs = seg.net.hosts()
        for j, h in enumerate(hosts):
            if not _lab._HOST_RE.match(h):
                raise ValueError(f"host name {h!r}: 1-16 of a-z 0-9 _")
            seg.ports[h] = f"p{j}"
            seg.addresses[h] = str(next(addrs))

    # --- lifecycle --------------------------------------------------------------------------

    def _build(self) -> None:
        for h in self._host_site:
            self._ns_add(self.netns(h))
        for seg in self._segments.values():
            self._ns_add(seg.netns)
            _run(["ip", "-n", seg.netns, "link", "add", "br0", "type", "bridge"])
            _run(["ip", "-n", seg.netns, "link", "set", "br0", "up"])
            dev = "eth1" if seg.name == BACKBONE else "eth0"
            for h, port in seg.ports.items():
                # made inside the bridge namespace, the peer straight into the host's: nothing
                # ever appears in the machine's own namespace
                _run(["ip", "-n", seg.netns, "link", "add", port, "type", "veth", "peer",
                      "name", dev, "netns", self.netns(h)])
                _run(["ip", "-n", seg.netns, "link", "set", port, "master", "br0"])
                _run(["ip", "-n", seg.netns, "link", "set", port, "up"])
                _run(["ip", "-n", self.netns(h), "addr", "add",
                      f"{seg.addresses[h]}/{seg.net.prefixlen}", "dev", dev])
                _run(["ip", "-n", self.netns(h), "link", "set", dev, "up"])

    def _end_process(self, proc: subprocess.Popen) -> None:
        _lab._end(proc)

    # --- hosts ------------------------------------------------------------------------------

    def netns(self, host: str) -> str:
        if host not in self._host_site:
            raise KeyError(f"no host {host!r} in this lab (has {list(self._host_site)})")
        return f"{self.prefix}-{host}"

    def site_of(self, host: str) -> str:
        self.netns(host)
        return self._host_site[host]

    def address(self, host: str, segment: str | None = None) -> str:
        """``host``'s address on ``segment`` (default: its site's LAN)."""
        seg = self._segments[segment or self.site_of(host)]
        try:
            return seg.addresses[host]
        except KeyError:
            raise KeyError(f"host {host!r} is not on {seg.name}") from None

    def names(self) -> list[str]:
        return list(self._host_site)

    def popen(self, host: str, argv: Sequence[str], **kwargs) -> subprocess.Popen:
        """Start ``argv`` inside ``host``'s namespace; the lab ends it when it closes."""
        if self._closed or not self._created:
            raise NetnsError("the lab is not started (use `with SitesLab(...) as lab`)")
        kwargs.setdefault("start_new_session", True)
        p = subprocess.Popen(["ip", "netns", "exec", self.netns(host), *argv], **kwargs)
        self._procs.append(p)
        return p

    # --- faults -----------------------------------------------------------------------------

    def link_down(self, host: str, segment: str | None = None) -> None:
        """Cut ``host``'s port on ``segment`` (default: its site's LAN)."""
        seg = self._segments[segment or self.site_of(host)]
        _run(["ip", "-n", seg.netns, "link", "set", seg.ports[host], "down"])

    def link_up(self, host: str, segment: str | None = None) -> None:
        seg = self._segments[segment or self.site_of(host)]
        _run(["ip", "-n", seg.netns, "link", "set", seg.ports[host], "up"])

    def set_shared_rate(self, kbit: float) -> None:
        raise NetnsError("a sites lab has no shared cap (use deploy.netns.lab.NetnsLab)")
