"""Private network namespace helpers, and the isolation they claim, asserted.

As root, the `private_netns` fixture (tests/conftest.py) has moved this pytest process into a namespace of
its own, or failed every test that uses it. The tests below then check the wall from inside: lo is the only
interface, every route goes via lo (224.0.0.0/4 included), a bus's multicast datagram arrives on lo with
TTL 0, and an address off this host is unreachable.
"""

from __future__ import annotations

import errno
import fcntl
import os
import socket
import struct
import subprocess
import sys
import textwrap
from pathlib import Path

import can
import pytest

from hil.bus import netns

ROOT = Path(__file__).resolve().parents[1]
root_only = pytest.mark.skipif(os.geteuid() != 0, reason="needs root")
# Linux values, not all exported by the socket module.
IP_PKTINFO, IP_RECVTTL, IP_TTL = getattr(socket, "IP_PKTINFO", 8), getattr(socket, "IP_RECVTTL", 12), 2
IP_MULTICAST_ALL = getattr(socket, "IP_MULTICAST_ALL", 49)
GROUP, PORT = "239.74.0.1", 45990  # a port no stack test uses (they take 46000 and up)


def _multicast_route_on_lo() -> bool:
    with open("/proc/net/route") as f:
        rows = [line.split() for line in f.readlines()[1:]]
    return any(r[0] == "lo" and r[1] == "000000E0" and r[7] == "000000F0" for r in rows)


def test_enter_is_idempotent(private_netns: bool) -> None:
    assert netns.enter_private_netns() is private_netns
    if private_netns:
        assert os.environ[netns.ENV_MARKER] == "1"
        assert [name for _, name in socket.if_nameindex()] == ["lo"]
        assert _multicast_route_on_lo()


# -- the isolation, asserted (root) -----------------------------------------------------------------------------

@root_only
def test_root_is_isolated(private_netns: bool) -> None:
    assert private_netns is True  # the fixture fails the run otherwise; this says so in one place
    assert os.environ[netns.ENV_MARKER] == "1"


@root_only
def test_ephemeral_ports_are_above_every_fixed_bus_port(private_netns: bool) -> None:
    # A transmit socket's ephemeral port must never be a port a bus's receiver binds.
    from hil.config import load_config

    lo, hi = map(int, open("/proc/sys/net/ipv4/ip_local_port_range").read().split())
    assert (lo, hi) == netns.EPHEMERAL_PORTS
    cfg = load_config()
    assert max(cfg.bus.ctrl.port, cfg.bus.wiring.port) < lo
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        assert lo <= s.getsockname()[1] <= hi


@root_only
def test_only_interface_is_lo_and_it_is_up(private_netns: bool) -> None:
    assert [name for _, name in socket.if_nameindex()] == ["lo"]
    with open("/proc/net/dev") as f:
        devs = [line.split(":")[0].strip() for line in f.readlines()[2:]]
    assert devs == ["lo"]
    # lo's flags from the kernel (SIOCGIFFLAGS; /sys/class/net may show the host's view, it is per mount).
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        raw = fcntl.ioctl(s, 0x8913, struct.pack("16sH22s", b"lo", 0, b""))
    assert struct.unpack("16sH22s", raw)[1] & 0x1  # IFF_UP


@root_only
def test_every_route_goes_via_lo(private_netns: bool) -> None:
    with open("/proc/net/route") as f:
        rows = [line.split() for line in f.readlines()[1:]]
    assert rows and {r[0] for r in rows} == {"lo"}
    assert _multicast_route_on_lo()
    assert not any(r[1] == "00000000" and r[7] == "00000000" for r in rows)  # no default route
    # The kernel's own answer: a datagram to a group, from a socket that names no interface (so the routing
    # table picks it), arrives on lo.
    for group in ("224.0.0.251", GROUP, "239.255.255.250"):
        r = _receiver(group)
        try:
            with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
                s.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, 0)
                s.sendto(b"route probe", (group, PORT))
            _, ifindex, dst, _ = _recv(r)
        finally:
            r.close()
        assert ifindex == socket.if_nametoindex("lo") and dst == group, group


@root_only
def test_nothing_off_this_host_is_reachable(private_netns: bool) -> None:
    for addr in ("192.0.2.1", "8.8.8.8", "10.0.0.1"):  # TEST-NET-1, a public and a private address
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s, pytest.raises(OSError) as exc:
            s.connect((addr, 53))
        assert exc.value.errno == errno.ENETUNREACH, addr


def _receiver(group: str = GROUP) -> socket.socket:
    """A plain socket that joins `group` on whatever interface the routing table gives (INADDR_ANY) and
    reports each datagram's arrival interface (IP_PKTINFO) and TTL (IP_RECVTTL)."""
    r = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    r.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    r.setsockopt(socket.IPPROTO_IP, IP_MULTICAST_ALL, 0)
    r.bind((group, PORT))
    r.setsockopt(socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP, socket.inet_aton(group) + socket.inet_aton("0.0.0.0"))
    r.setsockopt(socket.IPPROTO_IP, IP_PKTINFO, 1)
    r.setsockopt(socket.IPPROTO_IP, IP_RECVTTL, 1)
    r.settimeout(5.0)
    return r


def _recv(r: socket.socket) -> tuple[str, int, str, int]:
    """One datagram: (source address, arrival interface index, destination group, TTL)."""
    _, anc, _, src = r.recvmsg(4096, socket.CMSG_SPACE(12) + socket.CMSG_SPACE(4))
    info = {(level, kind): raw for level, kind, raw in anc}
    ifindex, _spec_dst, dst = struct.unpack("i4s4s", info[(socket.IPPROTO_IP, IP_PKTINFO)][:12])
    ttl = struct.unpack("i", info[(socket.IPPROTO_IP, IP_TTL)][:4])[0]
    return src[0], ifindex, socket.inet_ntoa(dst), ttl


@root_only
def test_bus_multicast_arrives_on_lo_with_ttl_0(private_netns: bool) -> None:
    r = _receiver()
    bus = can.Bus(interface="udp_loopback", channel=GROUP, port=PORT, fd=True, filtering="single",
                  bus_name="netns-probe")
    try:
        bus.send(can.Message(arbitration_id=0x123, data=b"netns", is_extended_id=False))
        src, ifindex, dst, ttl = _recv(r)
    finally:
        bus.shutdown()
        r.close()
    assert src == "127.0.0.1" and dst == GROUP
    assert ifindex == socket.if_nametoindex("lo")  # it arrived on lo, the only interface there is ...
    assert ttl == 0  # ... and with TTL 0, so no router would pass it on


@root_only
def test_fixture_fails_the_run_when_it_cannot_isolate(tmp_path: Path) -> None:
    """As root, a namespace that cannot be entered fails the tests that need it (not a warning)."""
    plugin = tmp_path / "netns_cannot_isolate.py"
    plugin.write_text(textwrap.dedent("""
        import hil.bus.netns as netns
        netns._state = False  # as enter_private_netns() leaves it after a failed unshare
    """))
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(p for p in (str(tmp_path), os.environ.get("PYTHONPATH"))
                                                        if p)}
    done = subprocess.run(
        [sys.executable, "-m", "pytest", "-q", "-p", "netns_cannot_isolate", "-p", "no:cacheprovider",
         "-p", "no:xdist", f"{Path(__file__)}::test_enter_is_idempotent"],
        capture_output=True, text=True, env=env, timeout=120, cwd=str(tmp_path), check=False,
    )
    assert done.returncode == 1, done.stdout + done.stderr
    assert "could not enter a private network namespace" in done.stdout, done.stdout
    assert "1 error" in done.stdout


@root_only
def test_ioctl_fallback_without_iproute2() -> None:
    pid = os.fork()
    if pid == 0:  # child: fresh namespace, then configure it without `ip`
        code = 1
        try:
            if netns._libc().unshare(netns.CLONE_NEWNET) == 0:
                netns._lo_up_ioctl()
                netns._route_ioctl()
                netns._route_ioctl()  # EEXIST is fine
                code = 0 if _multicast_route_on_lo() else 2
        finally:
            os._exit(code)
    _, status = os.waitpid(pid, 0)
    assert os.waitstatus_to_exitcode(status) == 0


def test_script(tmp_path: Path) -> None:
    env = {k: v for k, v in os.environ.items() if k != netns.ENV_MARKER}
    probe = "import os, socket; print([n for _, n in socket.if_nameindex()], os.environ.get('HIL_NETNS'))"
    done = subprocess.run(
        [str(ROOT / "scripts" / "netns"), sys.executable, "-c", probe],
        capture_output=True,
        text=True,
        env=env,
        timeout=30,
        check=True,
    )
    assert len(done.stderr.splitlines()) == 1 and done.stderr.startswith("netns: ")
    if os.geteuid() == 0 and "private" in done.stderr:
        assert done.stdout.strip() == "['lo'] 1"
        ports = subprocess.run([str(ROOT / "scripts" / "netns"), "cat", "/proc/sys/net/ipv4/ip_local_port_range"],
                               capture_output=True, text=True, env=env, timeout=30, check=True)
        assert tuple(map(int, ports.stdout.split())) == netns.EPHEMERAL_PORTS
    else:
        assert "running directly" in done.stderr


def test_not_root_is_reported_not_raised(monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture) -> None:
    monkeypatch.setattr(netns, "_state", None)
    monkeypatch.delenv(netns.ENV_MARKER, raising=False)
    monkeypatch.setattr(netns.os, "geteuid", lambda: 1000)
    assert netns.enter_private_netns() is False
    assert "not root" in caplog.text
    assert netns.enter_private_netns() is False  # cached, no second attempt


def test_marker_means_already_isolated(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(netns, "_state", None)
    monkeypatch.setenv(netns.ENV_MARKER, "1")
    assert netns.enter_private_netns() is True
