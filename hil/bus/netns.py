"""Private network namespace for runs and tests: multicast there physically cannot reach a network.

``enter_private_netns()`` moves the calling process (as root) into a fresh namespace that has only
``lo``, brings ``lo`` up and routes 224.0.0.0/4 to it (python-can's stock udp_multicast joins groups via
the routing table and needs that route). Children inherit the namespace; HIL_NETNS=1 tells them so.

Call it before starting threads: unshare(2) moves only the calling thread; threads started afterwards
inherit its namespace, threads already running stay outside.

``python -m hil.bus.netns`` sets up lo in the current namespace (used by scripts/netns without iproute2).
"""

from __future__ import annotations

import ctypes
import errno
import fcntl
import logging
import os
import shutil
import socket
import struct
import subprocess
import threading

log = logging.getLogger("hil.bus")

CLONE_NEWNET = 0x40000000
ENV_MARKER = "HIL_NETNS"
MULTICAST_NET, MULTICAST_MASK = "224.0.0.0", "240.0.0.0"

_SIOCGIFFLAGS, _SIOCSIFFLAGS, _SIOCADDRT = 0x8913, 0x8914, 0x890B
_IFF_UP = _RTF_UP = 0x1
_IFREQ = struct.Struct("16sH22s")  # struct ifreq: name + ifr_flags, padded to 40 bytes

_state: bool | None = None


class _Sockaddr(ctypes.Structure):
    # c_ubyte, not c_char: a c_char array stops copying at the first NUL (the port bytes are zero).
    _fields_ = [("sa_family", ctypes.c_ushort), ("sa_data", ctypes.c_ubyte * 14)]


class _RtEntry(ctypes.Structure):  # struct rtentry from <net/route.h>
    _fields_ = [
        ("rt_pad1", ctypes.c_ulong),
        ("rt_dst", _Sockaddr),
        ("rt_gateway", _Sockaddr),
        ("rt_genmask", _Sockaddr),
        ("rt_flags", ctypes.c_ushort),
        ("rt_pad2", ctypes.c_short),
        ("rt_pad3", ctypes.c_ulong),
        ("rt_pad4", ctypes.c_void_p),
        ("rt_metric", ctypes.c_short),
        ("rt_dev", ctypes.c_char_p),
        ("rt_mtu", ctypes.c_ulong),
        ("rt_window", ctypes.c_ulong),
        ("rt_irtt", ctypes.c_ushort),
    ]


def _libc() -> ctypes.CDLL:
    return ctypes.CDLL(None, use_errno=True)


def _sockaddr_in(addr: str) -> _Sockaddr:
    data = struct.pack("!H4s8x", 0, socket.inet_aton(addr))
    return _Sockaddr(socket.AF_INET, (ctypes.c_ubyte * 14)(*data))


def _lo_up_ioctl() -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        raw = fcntl.ioctl(s, _SIOCGIFFLAGS, _IFREQ.pack(b"lo", 0, b""))
        flags = _IFREQ.unpack(raw)[1]
        fcntl.ioctl(s, _SIOCSIFFLAGS, _IFREQ.pack(b"lo", flags | _IFF_UP, b""))


def _route_ioctl() -> None:
    rt = _RtEntry()
    rt.rt_dst, rt.rt_genmask = _sockaddr_in(MULTICAST_NET), _sockaddr_in(MULTICAST_MASK)
    rt.rt_gateway = _Sockaddr(socket.AF_INET)
    rt.rt_flags, rt.rt_dev = _RTF_UP, b"lo"
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        if _libc().ioctl(s.fileno(), _SIOCADDRT, ctypes.byref(rt)) != 0:
            err = ctypes.get_errno()
            if err != errno.EEXIST:
                raise OSError(err, f"SIOCADDRT {MULTICAST_NET}/4 dev lo: {os.strerror(err)}")


IGMP_MAX_MEMBERSHIPS = 256
_MEMBERSHIPS = "/proc/sys/net/ipv4/igmp_max_memberships"


def raise_memberships() -> None:
    """Let one socket join up to 256 groups in this namespace (the default is 20), so that every bus
    object of the stack needs one socket: the bus tap's 54 ids and the supervisor's 30 then keep
    the kernel's arrival order without merging sockets. Best effort: only the namespace's root may."""
    try:
        with open(_MEMBERSHIPS, "w") as fh:
            fh.write(str(IGMP_MAX_MEMBERSHIPS))
    except OSError as exc:
        log.debug("%s not raised: %s", _MEMBERSHIPS, exc)


# Ephemeral ports in the private namespace: above every fixed bus port (the defaults 43110/43111, the
# tests' and the experiments' port blocks), so that a bus's transmit socket, bound to an ephemeral port,
# never takes the port another bus's receiver is about to bind (EADDRINUSE, seen once in a full suite).
EPHEMERAL_PORTS = (61000, 65000)
_PORT_RANGE = "/proc/sys/net/ipv4/ip_local_port_range"


def raise_ephemeral_ports() -> None:
    """Best effort, like raise_memberships: only the namespace's root may."""
    try:
        with open(_PORT_RANGE, "w") as fh:
            fh.write(f"{EPHEMERAL_PORTS[0]} {EPHEMERAL_PORTS[1]}")
    except OSError as exc:
        log.debug("%s not set: %s", _PORT_RANGE, exc)


def setup_loopback() -> None:
    """Bring lo up and route multicast to it in the current namespace (iproute2 if present, else ioctls)."""
    raise_memberships()
    raise_ephemeral_ports()
    ip = shutil.which("ip")
    if ip is None:
        _lo_up_ioctl()
        _route_ioctl()
        return
    for cmd in ([ip, "link", "set", "lo", "up"], [ip, "route", "replace", f"{MULTICAST_NET}/4", "dev", "lo"]):
        done = subprocess.run(cmd, capture_output=True, text=True, check=False)
        if done.returncode:
            raise OSError(errno.EIO, f"{' '.join(cmd)}: {done.stderr.strip()}")


def _not_isolated(reason: str) -> bool:
    global _state
    log.warning("not isolating the network: %s; multicast stays on 127.0.0.1 with TTL 0", reason)
    _state = False
    return False


def enter_private_netns() -> bool:
    """Move this process into a new network namespace; True if isolated (now or already), else False."""
    global _state
    if _state is not None:
        return _state
    if os.environ.get(ENV_MARKER) == "1":
        log.info("already in a private network namespace (%s=1)", ENV_MARKER)
        _state = True
        return True
    if os.geteuid() != 0:
        return _not_isolated("not root")
    if threading.active_count() > 1:
        log.warning(
            "entering a network namespace with %d threads running; only this one moves", threading.active_count()
        )
    libc = _libc()
    # Keep a handle on the old namespace so a half-configured new one can be left again.
    old = os.open("/proc/self/ns/net", os.O_RDONLY)
    try:
        if libc.unshare(CLONE_NEWNET) != 0:
            err = ctypes.get_errno()
            return _not_isolated(f"unshare(CLONE_NEWNET) failed: errno {err} ({os.strerror(err)})")
        try:
            setup_loopback()
        except OSError as exc:
            libc.setns(old, CLONE_NEWNET)
            return _not_isolated(f"could not set up lo in the new namespace: {exc}")
    finally:
        os.close(old)
    os.environ[ENV_MARKER] = "1"
    log.info("entered a private network namespace (lo only, %s/4 via lo)", MULTICAST_NET)
    _state = True
    return True


_can_unshare: bool | None = None


def private_netns_argv(argv: list[str]) -> list[str] | None:
    """`argv` run in a fresh private network namespace of its own (lo only, multicast via lo), or None where
    this process cannot make one (not root, or unshare(1) missing or refused). A campaign's stack run goes
    there, so that concurrent runs on one host never share a bus, whatever their ports."""
    global _can_unshare
    import sys

    unshare = shutil.which("unshare")
    if os.geteuid() != 0 or unshare is None:
        return None
    if _can_unshare is None:
        _can_unshare = subprocess.run([unshare, "--net", "true"], capture_output=True, check=False).returncode == 0
    if not _can_unshare:
        return None
    return [unshare, "--net", "--", sys.executable, "-m", "hil.bus.netns", "--exec", *argv]


def _main(argv: list[str]) -> None:
    setup_loopback()
    if argv[:1] == ["--exec"] and len(argv) > 1:
        os.environ[ENV_MARKER] = "1"
        os.execvp(argv[1], argv[1:])


if __name__ == "__main__":
    import sys

    _main(sys.argv[1:])
