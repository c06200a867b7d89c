"""Three "hosts" (network namespaces joined by veth links) and a Python Zenoh router between them.

Layout: namespace ``R`` runs ``itsobs-mesh router``; hosts ``H1`` and ``H2`` each have one veth
link to ``R`` only (10.77.1.0/24 and 10.77.2.0/24, no route between H1 and H2), so every message
between them crosses the router.  Processes on the hosts join as Zenoh clients with
``security.client_via_routers`` (1 s lease, fast reconnect).  Cutting H1's link must be seen by
H2 as H1's liveliness token going away well inside the 10 s Zenoh default lease, and restoring
it must bring H1 back without restarting anything.

Needs root and iproute2.  Skips when namespaces are unavailable, unless ``ITSOBS_REQUIRE_NETNS=1``
(CI), where that is a failure.
"""

from __future__ import annotations

import os
import secrets
import shutil
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))
from zenoh_probe import Probe, RouterProcess  # noqa: E402

from itsobs_mesh.runtime import security  # noqa: E402

pytestmark = [pytest.mark.integration, pytest.mark.netns]

ROUTER_PORT = 7447          # namespaces are private: no clash with anything on the machine
DETECT_TIMEOUT_S = 5.0      # the 1 s lease must be noticed well before Zenoh's 10 s default
HEAL_TIMEOUT_S = 10.0


def _ip(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    proc = subprocess.run(["ip", *args], capture_output=True, text=True, timeout=10)
    if check and proc.returncode != 0:
        raise RuntimeError(f"ip {' '.join(args)} failed: {proc.stderr.strip()}")
    return proc


def _netns_unavailable() -> str | None:
    if shutil.which("ip") is None:
        return "iproute2 'ip' is not installed"
    if os.geteuid() != 0:
        return "network namespaces need root"
    name = f"itsobs-probe-{os.getpid()}-{secrets.token_hex(2)}"
    try:
        proc = _ip("netns", "add", name, check=False)
        if proc.returncode != 0:
            return f"cannot create a network namespace: {proc.stderr.strip()}"
    finally:
        _ip("netns", "del", name, check=False)
    return None


@dataclass(frozen=True)
class Hosts:
    router_ns: str
    host_ns: tuple[str, str]          # H1, H2
    host_links: tuple[str, str]       # the host-side veth of H1, H2
    router_addr: tuple[str, str]      # the router's address as seen from H1, H2

    def exec_prefix(self, ns: str) -> tuple[str, ...]:
        return ("ip", "netns", "exec", ns)


@pytest.fixture
def three_hosts():
    reason = _netns_unavailable()
    if reason is not None:
        if os.environ.get("ITSOBS_REQUIRE_NETNS") == "1":
            pytest.fail(f"ITSOBS_REQUIRE_NETNS=1 but {reason}")
        pytest.skip(reason)
    tag = f"{os.getpid() % 10000:04d}{secrets.token_hex(2)}"      # 8 chars; veth names <= 15
    r, h1, h2 = (f"itsobs-{tag}-{x}" for x in ("r", "h1", "h2"))
    created = []
    try:
        for ns in (r, h1, h2):
            _ip("netns", "add", ns)
            created.append(ns)
            _ip("-n", ns, "link", "set", "lo", "up")
        for i, h in ((1, h1), (2, h2)):
            rside, hside = f"i{tag}r{i}", f"i{tag}h{i}"
            _ip("link", "add", rside, "netns", r, "type", "veth", "peer", "name", hside, "netns", h)
            _ip("-n", r, "addr", "add", f"10.77.{i}.1/24", "dev", rside)
            _ip("-n", h, "addr", "add", f"10.77.{i}.2/24", "dev", hside)
            _ip("-n", r, "link", "set", rside, "up")
            _ip("-n", h, "link", "set", hside, "up")
        yield Hosts(r, (h1, h2), (f"i{tag}h1", f"i{tag}h2"), ("10.77.1.1", "10.77.2.1"))
    finally:
        for ns in created:           # deleting a namespace deletes its veth ends too
            _ip("netns", "del", ns, check=False)


def _client_config(tmp_path: Path, name: str, router_addr: str) -> Path:
    return security.write_json5(tmp_path / f"{name}.json5",
                                security.client_via_routers([f"tcp/{router_addr}:{ROUTER_PORT}"]))


def _alive(name: str, kind: str, after: float = 0.0):
    return lambda ev: (ev["ev"] == "alive" and ev["key"].endswith(f"/alive/av/{name}")
                       and ev["kind"] == kind and ev["t"] > after)


def _msg_from(name: str, after: float = 0.0):
    return lambda ev: ev["ev"] == "msg" and ev["key"].endswith(f"/av/{name}/msg") and ev["t"] > after


def test_hosts_have_no_direct_route(three_hosts):
    """The layout forces traffic through the router: H1 cannot even reach H2's subnet."""
    h1, _ = three_hosts.host_ns
    routes = _ip("-n", h1, "route").stdout
    assert "10.77.1.0/24" in routes and "10.77.2." not in routes


def test_traffic_through_router_link_cut_and_heal(three_hosts, tmp_path):
    hosts = three_hosts
    run = f"netns{secrets.token_hex(3)}"
    (h1, h2), (link1, _) = hosts.host_ns, hosts.host_links
    with RouterProcess(["--listen", f"tcp/0.0.0.0:{ROUTER_PORT}"], prefix=hosts.exec_prefix(hosts.router_ns)) as router, \
            Probe(_client_config(tmp_path, "a", hosts.router_addr[0]), run, "a", hosts.exec_prefix(h1)) as a, \
            Probe(_client_config(tmp_path, "b", hosts.router_addr[1]), run, "b", hosts.exec_prefix(h2)) as b:
        for p in (a, b):
            p.wait_for(lambda ev: ev["ev"] == "ready", 20)
        # Traffic flows both ways through the router, and each sees the other alive.
        b.wait_for(_msg_from("a"), 10)
        a.wait_for(_msg_from("b"), 10)
        b.wait_for(_alive("a", "put"), 10)

        t_down = time.monotonic()
        _ip("-n", h1, "link", "set", link1, "down")
        gone = b.wait_for(_alive("a", "delete", t_down), DETECT_TIMEOUT_S)
        detect_s = gone["t"] - t_down
        # After the token is gone, nothing more arrives from a while its link is down.
        time.sleep(0.3)
        t_quiet = time.monotonic()
        time.sleep(0.5)
        assert not [ev for ev in b.events if _msg_from("a", t_quiet)(ev)]

        t_up = time.monotonic()
        _ip("-n", h1, "link", "set", link1, "up")
        back = b.wait_for(_alive("a", "put", t_up), HEAL_TIMEOUT_S)
        b.wait_for(_msg_from("a", back["t"]), 5)
        a.wait_for(_msg_from("b", t_up), 5)
        heal_s = back["t"] - t_up
        print(f"\nnetns: link cut seen by the other host after {detect_s:.3f} s, "
              f"healed {heal_s:.3f} s after link up (lease {security.LEASE_MS} ms)")
        assert router.proc.poll() is None
    assert router.proc.returncode == 0
    assert a.proc.returncode == 0 and b.proc.returncode == 0
