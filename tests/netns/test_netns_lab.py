"""The namespace lab itself: isolation, addressing, the shared rate cap, dropouts, cleanup."""

from __future__ import annotations

import subprocess
import sys
import textwrap

import pytest

from deploy.netns import cleanup_leftovers, list_namespaces
from tests.support.netns_support import NetnsLab, require_netns

pytestmark = pytest.mark.netns

# A tiny TCP sink and source (stdlib only) run inside the namespaces.
SINK = textwrap.dedent("""
    import socket, sys, time
    s = socket.socket(); s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    s.bind((sys.argv[1], 9000)); s.listen(1); s.settimeout(float(sys.argv[2]))
    c, _ = s.accept(); c.settimeout(float(sys.argv[2])); n = 0; t0 = None
    try:
        while True:
            b = c.recv(65536)
            if not b: break
            if t0 is None: t0 = time.monotonic()
            n += len(b)
    except OSError:
        pass
    print(n, time.monotonic() - (t0 or time.monotonic()), flush=True)
""")
SOURCE = textwrap.dedent("""
    import socket, sys, time
    c = socket.create_connection((sys.argv[1], 9000), timeout=5)
    end = time.monotonic() + float(sys.argv[2]); chunk = b"x" * 4096
    c.settimeout(1.0)
    while time.monotonic() < end:
        try: c.send(chunk)
        except socket.timeout: pass
    c.close()
""")


def _transfer(lab: NetnsLab, src: str, dst: str, seconds: float) -> float:
    """Bytes per second a TCP stream from ``src`` to ``dst`` achieved for ``seconds``."""
    sink = lab.popen(dst, [sys.executable, "-c", SINK, lab.address(dst), str(seconds + 5)],
                     stdout=subprocess.PIPE, text=True)
    for _ in range(50):  # wait (bounded) until the sink listens
        r = lab.run(dst, ["ss", "-ltn"], check=False)
        if ":9000" in r.stdout:
            break
        __import__("time").sleep(0.05)
    lab.run(src, [sys.executable, "-c", SOURCE, lab.address(dst), str(seconds)],
            timeout=seconds + 10)
    out, _ = sink.communicate(timeout=seconds + 10)
    n, dt = out.split()
    return float(n) / max(float(dt), 1e-3)


def _reachable(lab: NetnsLab, src: str, addr: str) -> bool:
    code = ("import socket,sys\ns=socket.socket(socket.AF_INET,socket.SOCK_DGRAM)\n"
            "s.settimeout(0.5)\ns.connect((sys.argv[1],9))\n"
            "try:\n  s.send(b'x'); s.recv(1)\nexcept ConnectionRefusedError:\n  print('up')\n"
            "except OSError as e:\n  print('no', e)\n")
    r = lab.run(src, [sys.executable, "-c", code, addr], check=False)
    return r.stdout.startswith("up")  # an ICMP port-unreachable came back: the host answered


def test_hosts_talk_only_inside_the_lab_and_links_drop_out():
    require_netns()
    with NetnsLab(["gcs", "r1", "r2"]) as lab:
        names = set(list_namespaces())
        assert {lab.host(h).netns for h in lab.names()} | {lab.bridge_ns} <= names
        assert lab.address("gcs") == "10.213.7.1" and lab.address("r2") == "10.213.7.3"
        assert _reachable(lab, "r1", lab.address("r2"))
        # no default route: nothing outside the /24 is reachable from a host
        routes = lab.run("r1", ["ip", "route", "show"]).stdout
        assert "default" not in routes and "10.213.7.0/24" in routes
        lab.link_down("r2")
        assert not lab.link_is_up("r2")
        assert not _reachable(lab, "r1", lab.address("r2"))
        assert _reachable(lab, "r1", lab.address("gcs"))
        lab.link_up("r2")
        assert _reachable(lab, "r1", lab.address("r2"))
        prefix = lab.prefix
    assert not [n for n in list_namespaces() if n.startswith(prefix)]


@pytest.mark.slow
def test_shared_cap_limits_all_hosts_together():
    require_netns()
    with NetnsLab(["a", "b", "c"], shared_rate_kbit=800) as lab:
        rate = _transfer(lab, "a", "b", 2.0) * 8 / 1000  # kbit/s
        stats = lab.shared_cap_stats()
    # the cap passes about 800 kbit/s of frames; TCP goodput is a little under it
    assert 400 < rate < 900, rate
    assert stats["bytes"] > 0


@pytest.mark.slow
def test_an_uncapped_host_talks_around_the_shared_cap():
    require_netns()
    with NetnsLab(["a", "b", "obs"], shared_rate_kbit=800, uncapped=("obs",)) as lab:
        before = lab.shared_cap_stats()["bytes"]
        to_obs = _transfer(lab, "a", "obs", 1.0) * 8 / 1000
        around = lab.shared_cap_stats()["bytes"] - before
        to_b = _transfer(lab, "a", "b", 1.0) * 8 / 1000
        through = lab.shared_cap_stats()["bytes"] - before - around
    # to and from the observer: neither limited nor counted; between the others: both
    assert to_obs > 5 * 800 and around < 20_000, (to_obs, around)
    assert to_b < 900 and through > 50_000, (to_b, through)


def test_lab_is_removed_when_the_test_body_fails():
    require_netns()
    with pytest.raises(RuntimeError, match="boom"), NetnsLab(["x", "y"]) as lab:
        prefix = lab.prefix
        p = lab.popen("x", ["sleep", "30"])
        raise RuntimeError("boom")
    assert p.poll() is not None  # the process started inside was ended
    assert not [n for n in list_namespaces() if n.startswith(prefix)]


def test_cleanup_removes_labs_of_dead_processes():
    require_netns()
    # a child builds a lab and dies without cleaning up (SIGKILL skips atexit)
    code = ("import os,sys,signal\nsys.path.insert(0, sys.argv[1])\n"
            "from deploy.netns import NetnsLab\nlab = NetnsLab(['q']).start()\n"
            "print(lab.prefix, flush=True)\nos.kill(os.getpid(), signal.SIGKILL)\n")
    from tests.support.netns_support import ROOT

    r = subprocess.run([sys.executable, "-c", code, str(ROOT)], capture_output=True, text=True,
                       timeout=30)
    prefix = r.stdout.strip()
    assert prefix and [n for n in list_namespaces() if n.startswith(prefix)]
    gone = cleanup_leftovers()
    assert any(n.startswith(prefix) for n in gone)
    assert not [n for n in list_namespaces() if n.startswith(prefix)]


def test_bad_arguments_are_refused_before_anything_is_created():
    with pytest.raises(ValueError, match="distinct"):
        NetnsLab(["a", "a"])
    with pytest.raises(ValueError, match="private"):
        NetnsLab(["a"], subnet="8.8.8.0/24")
    with pytest.raises(ValueError, match="host name"):
        NetnsLab(["A/b"])
