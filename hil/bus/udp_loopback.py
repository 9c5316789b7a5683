"""python-can interface ``udp_loopback``: CAN frames as UDP/IPv4 multicast that stays on the host.

python-can's own ``udp_multicast`` joins the group on the default interface with TTL 1, so frames reach the
LAN; it sends and receives on one socket bound to the shared port, so a process cannot tell its own echoes
from a peer's frames; a stray datagram makes ``recv()`` raise; and every process unpacks every frame on the
bus before ``can_filters`` are applied in Python. This bus fixes all four.

Wire format: one frame per datagram in SocketCAN's own layout, ``struct can_frame`` (16 bytes) for
classic frames and ``struct canfd_frame`` (72 bytes) for CAN FD, little-endian, told apart by the
datagram's length as the kernel does (CAN_MTU / CANFD_MTU). That is what a vcan carries, and it costs
one ``struct`` call a frame where python-can's msgpack format costs several microseconds.

Filtering (``filtering=``):
  * ``"groups"`` (default): acceptance filters as multicast groups, so the kernel does what a CAN
    controller's hardware filter does. Each 11-bit id has its own group on the bus's port,
    ``group(id) = A.B.(id >> 8).(id & 0xFF)`` where ``A.B`` are the first two octets of ``channel``
    (its last two are ignored, so the default 239.74.0.1 means 239.74.0.0-239.74.7.255). A sender sends
    each frame to its id's group; a receiver joins exactly the groups of the ids its ``can_filters``
    accept, so frames it does not accept never wake it. ``can_filters`` are required (there is no
    "accept everything" default: pass :data:`ACCEPT_ALL` for a bus logger, :data:`ACCEPT_NONE` for a
    node that only sends). Only standard (11-bit) frames are carried. ``channel`` must lie in
    239.0.0.0/8 (administratively scoped, RFC 2365), since a bus claims 2048 addresses of it.
    Neither mode interoperates with python-can's ``udp_multicast`` (msgpack datagrams).
  * ``"single"``: one group (``channel`` itself) per bus; every receiver gets every frame and
    ``can_filters`` are applied in Python after unpacking.
All nodes on one port must use the same mode.

Sockets:
  * tx: bound to (interface_address, ephemeral port), TTL ``hop_limit`` (0 by default), multicast loop
    on, IP_MULTICAST_IF ``interface_address``. Single mode: connected to (group, port); groups mode:
    ``sendto(group(id), port)``. Its unique source address is how echoes are recognised exactly.
  * rx, single mode: one socket bound to (group, port), member of the group on ``interface_address``.
  * rx, groups mode: sockets bound to (INADDR_ANY, port) with IP_MULTICAST_ALL 0 (a socket gets only
    the groups it joined itself), each joined to at most net.ipv4.igmp_max_memberships groups (20 by
    default) on ``interface_address``; as many sockets as the accepted ids need. With a loopback
    ``interface_address`` they are also bound to device ``lo``, so a unicast datagram from the network
    to the port cannot reach them. ``fileno()`` is an epoll fd watching all of them; frames queued on
    several sockets are returned in kernel arrival order (receive timestamps).
  * every rx socket: 4 MiB receive buffer, kernel receive timestamps, non-blocking.
"""

from __future__ import annotations

import errno
import ipaddress
import logging
import os
import select
import socket
import struct
import time
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import can
from can import BusABC, CanProtocol, Message
from can.typechecking import AutoDetectedConfig, CanFilters

log = logging.getLogger("hil.bus")

Filtering = Literal["groups", "single"]
FILTERING_MODES: tuple[Filtering, ...] = ("groups", "single")

DEFAULT_GROUP = "239.74.0.1"
DEFAULT_PORT = 43001
RCVBUF_BYTES = 4 * 1024 * 1024
STANDARD_IDS = 0x800  # 11-bit ids 0..0x7FF: the ids groups mode carries
GROUPS_SCOPE = ipaddress.ip_network("239.0.0.0/8")

#: Every standard id (a bus logger). In groups mode this joins 2048 groups on ~103 sockets.
ACCEPT_ALL: CanFilters = [{"can_id": 0, "can_mask": 0}]
#: No standard id (bit 11 set is impossible): a node that only sends. ``[]`` would mean "all" to python-can.
ACCEPT_NONE: CanFilters = [{"can_id": STANDARD_IDS, "can_mask": STANDARD_IDS}]

NEED_FILTERS = (
    "groups filtering needs can_filters: the ids this node accepts "
    "(e.g. accept_ids([...]); ACCEPT_ALL for a logger, ACCEPT_NONE to only send)"
)

# Linux values missing from Python's socket module.
_SO_RCVBUFFORCE = getattr(socket, "SO_RCVBUFFORCE", 33)
_SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35)
_SO_BINDTODEVICE = getattr(socket, "SO_BINDTODEVICE", 25)
_IP_MULTICAST_ALL = getattr(socket, "IP_MULTICAST_ALL", 49)

_IGMP_MAX_MEMBERSHIPS = Path("/proc/sys/net/ipv4/igmp_max_memberships")
_DEFAULT_MAX_MEMBERSHIPS = 20
_MAX_DATAGRAM = 128  # a frame is 16 (classic) or 72 (FD) bytes; anything longer is not one
# SocketCAN's frame layouts (linux/can.h), little-endian: can_id, len, flags (FD) / pad, res0, res1 / len8_dlc.
_CLASSIC = struct.Struct("<IBBBB8s")
_FD = struct.Struct("<IBBBB64s")
CAN_MTU, CANFD_MTU = _CLASSIC.size, _FD.size
_EFF_FLAG, _RTR_FLAG, _ERR_FLAG = 0x80000000, 0x40000000, 0x20000000
_EFF_MASK = 0x1FFFFFFF
_CANFD_BRS, _CANFD_ESI, _CANFD_FDF = 0x01, 0x02, 0x04
_FD_LENGTHS = frozenset((*range(9), 12, 16, 20, 24, 32, 48, 64))
_TIMESPEC = struct.Struct("@ll")
_ANCILLARY = socket.CMSG_SPACE(_TIMESPEC.size)
_NO_STAMP = (1 << 62, 0)  # sorts after every real timestamp
_WARN_FIRST = 3


@dataclass(frozen=True, slots=True)
class BusStats:
    frames_sent: int
    frames_received: int
    echoes_dropped: int
    bad_datagrams: int


def accept_ids(ids: Iterable[int]) -> CanFilters:
    """``can_filters`` accepting exactly these standard (11-bit) ids."""
    out: CanFilters = []
    for i in sorted(set(ids)):
        if not 0 <= i < STANDARD_IDS:
            raise ValueError(f"id 0x{i:X} is not a standard (11-bit) CAN id")
        out.append({"can_id": i, "can_mask": STANDARD_IDS - 1, "extended": False})
    return out


def accepted_ids(filters: CanFilters) -> frozenset[int]:
    """The standard ids 0..0x7FF that python-can ``filters`` accept (``id & mask == can_id & mask``).

    A filter with ``"extended": True`` accepts none of them (groups mode carries no extended frames).
    """
    out: set[int] = set()
    for f in filters:
        try:
            can_id, mask = int(f["can_id"]), int(f["can_mask"])
        except (KeyError, TypeError, ValueError):
            raise ValueError(f"a CAN filter needs integer 'can_id' and 'can_mask', got {f!r}") from None
        if f.get("extended"):
            continue
        if can_id & mask & ~(STANDARD_IDS - 1):
            continue  # asks for bits above 11: no standard id matches
        fixed, free = can_id & mask & (STANDARD_IDS - 1), ~mask & (STANDARD_IDS - 1)
        sub = free  # enumerate every subset of the free bits
        while True:
            out.add(fixed | sub)
            if sub == 0:
                break
            sub = (sub - 1) & free
    return frozenset(out)


def group_prefix(group: str) -> str:
    """"A.B" of a groups-mode bus address A.B.x.y."""
    a, b, _, _ = group.split(".")
    return f"{a}.{b}"


def igmp_max_memberships() -> int:
    """Groups one socket may join in this network namespace (net.ipv4.igmp_max_memberships)."""
    try:
        return max(1, int(_IGMP_MAX_MEMBERSHIPS.read_text()))
    except (OSError, ValueError):
        return _DEFAULT_MAX_MEMBERSHIPS


def _set_rcvbuf(sock: socket.socket, want: int) -> int:
    """Ask for ``want`` bytes of receive buffer and return what the kernel reports.

    SO_RCVBUFFORCE (root only) ignores net.core.rmem_max, so nothing system-wide has to change; without
    root SO_RCVBUF is capped at rmem_max. Linux reports twice the request (it adds bookkeeping overhead).
    """
    if os.geteuid() == 0:
        try:
            sock.setsockopt(socket.SOL_SOCKET, _SO_RCVBUFFORCE, want)
        except OSError:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, want)
    else:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, want)
    got = sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)
    if got < want:
        log.warning(
            "receive buffer %d B < requested %d B (net.core.rmem_max caps it); frames may be lost under load",
            got,
            want,
        )
    return got


def _stamp(ancillary: list[tuple[int, int, bytes]]) -> tuple[int, int]:
    for level, kind, payload in ancillary:
        if level == socket.SOL_SOCKET and kind == _SO_TIMESTAMPNS:
            return _TIMESPEC.unpack(payload)
    return _NO_STAMP


def _check_addresses(group: str, interface_address: str, hop_limit: int, port: int, filtering: str) -> None:
    if filtering not in FILTERING_MODES:
        raise ValueError(f"filtering must be one of {FILTERING_MODES}, got {filtering!r}")
    g = ipaddress.ip_address(group)
    if g.version != 4 or not g.is_multicast:
        raise ValueError(f"channel must be an IPv4 multicast group (224.0.0.0/4), got {group!r}")
    if filtering == "groups" and g not in GROUPS_SCOPE:
        raise ValueError(f"groups filtering needs channel in {GROUPS_SCOPE} (its A.B names the bus), got {group!r}")
    iface = ipaddress.ip_address(interface_address)
    if iface.version != 4:
        raise ValueError(f"interface_address must be IPv4, got {interface_address!r}")
    if not 0 <= hop_limit <= 255:
        raise ValueError(f"hop_limit must be 0..255, got {hop_limit}")
    if hop_limit and iface.is_loopback:
        raise ValueError("hop_limit must be 0 on the loopback interface (frames must not leave the host)")
    if not 1 <= port <= 65535:
        raise ValueError(f"port must be 1..65535, got {port}")


class LoopbackMulticastBus(BusABC):
    """CAN over IPv4 multicast on one host (see module docstring).

    :param channel: IPv4 multicast address naming the bus. Single mode: the bus's group. Groups mode:
        only its first two octets A.B count (it must be in 239.0.0.0/8); id N goes to A.B.(N >> 8).(N & 0xFF).
    :param port: UDP port; give every logical bus its own.
    :param interface_address: local address whose interface carries the groups; keep 127.0.0.1 unless a
        multi-host run is configured on purpose.
    :param hop_limit: IPv4 TTL; must be 0 on loopback.
    :param fd: accept and send CAN FD frames; if False, received FD frames count as bad datagrams.
    :param receive_own_messages: deliver own frames back (``is_rx=False``) instead of dropping them; in
        groups mode only those the filters accept (as SocketCAN does).
    :param bus_name: label put into ``Message.channel`` of received frames (shows up in candump logs).
    :param rcvbuf: receive buffer per rx socket, bytes.
    :param filtering: ``"groups"`` (kernel acceptance filters, default) or ``"single"``.
    :param can_filters: python-can filters; required in groups mode, where they decide the groups joined.
        ``set_filters`` later re-joins (frames of kept ids are not disturbed; ``None`` raises ValueError).
    """

    def __init__(
        self,
        channel: str = DEFAULT_GROUP,
        port: int = DEFAULT_PORT,
        interface_address: str = "127.0.0.1",
        hop_limit: int = 0,
        fd: bool = True,
        receive_own_messages: bool = False,
        bus_name: str | None = None,
        rcvbuf: int = RCVBUF_BYTES,
        filtering: Filtering = "groups",
        can_filters: CanFilters | None = None,
        **kwargs: Any,
    ) -> None:
        port, hop_limit = int(port), int(hop_limit)
        _check_addresses(channel, interface_address, hop_limit, port, filtering)
        if filtering == "groups":
            if not can_filters:
                raise ValueError(NEED_FILTERS)
            accepted_ids(can_filters)  # malformed filters fail before any socket is opened
        self.filtering: Filtering = filtering
        self.group, self.port, self.interface_address = channel, port, interface_address
        self.hop_limit = hop_limit
        self.bus_name = bus_name or f"{channel}:{port}"
        self.channel_info = f"udp_loopback {channel}:{port} via {interface_address} ({self.bus_name}, {filtering})"
        self._receive_own = receive_own_messages
        self._can_protocol = CanProtocol.CAN_FD if fd else CanProtocol.CAN_20
        self.frames_sent = self.frames_received = self.echoes_dropped = self.bad_datagrams = 0
        self._last_send_timeout: float | None = None
        self._rcvbuf = rcvbuf
        self.rcvbuf_bytes = 0
        self._socks: list[socket.socket] = []
        self._by_fd: dict[int, socket.socket] = {}
        self._joined: dict[socket.socket, set[int]] = {}  # groups mode: rx socket -> ids it is a member of
        self._member_of: dict[int, socket.socket] = {}  # groups mode: id -> its rx socket
        self._capacity: dict[socket.socket, int] = {}
        self._epoll: select.epoll | None = None
        self._tx: socket.socket | None = None
        try:
            if filtering == "groups":
                prefix = group_prefix(channel)
                self._dests = [(f"{prefix}.{i >> 8}.{i & 0xFF}", port) for i in range(STANDARD_IDS)]
                self._mreqs = [socket.inet_aton(g) + socket.inet_aton(interface_address) for g, _ in self._dests]
                self._max_members = igmp_max_memberships()
                self._epoll = select.epoll()
            else:
                self._add_rx(self._open_rx_single())
            self._tx = self._open_tx()
            self.source_address: tuple[str, int] = self._tx.getsockname()
            # Calls set_filters -> _apply_filters, which joins the groups in groups mode.
            super().__init__(channel=channel, can_filters=can_filters, **kwargs)
        except BaseException:
            self._close_all()
            raise

    # -- sockets -----------------------------------------------------------------------------------------

    def _rx_options(self, sock: socket.socket) -> None:
        self.rcvbuf_bytes = _set_rcvbuf(sock, self._rcvbuf)
        sock.setsockopt(socket.SOL_SOCKET, _SO_TIMESTAMPNS, 1)
        # Non-blocking so recv(timeout=0) costs one syscall; waits go through select()/epoll.
        sock.setblocking(False)

    def _open_rx_single(self) -> socket.socket:
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            # Every process of the stack binds the same (group, port).
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            # Without this Linux delivers every group joined by any socket on the host for this port.
            sock.setsockopt(socket.IPPROTO_IP, _IP_MULTICAST_ALL, 0)
            sock.bind((self.group, self.port))
            mreq = socket.inet_aton(self.group) + socket.inet_aton(self.interface_address)
            sock.setsockopt(socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP, mreq)
            self._rx_options(sock)
        except OSError as exc:
            sock.close()
            raise can.CanInitializationError(f"cannot join {self.group}:{self.port}: {exc}") from exc
        return sock

    def _open_rx_groups(self) -> socket.socket:
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            # Only the groups this very socket joined; the default (1) would deliver every group any
            # socket of the host joined on this port, which is exactly the load this mode removes.
            sock.setsockopt(socket.IPPROTO_IP, _IP_MULTICAST_ALL, 0)
            if ipaddress.ip_address(self.interface_address).is_loopback:
                # Bound to INADDR_ANY the socket would also take unicast datagrams for the port from any
                # interface; on lo only (unprivileged since Linux 5.7).
                try:
                    sock.setsockopt(socket.SOL_SOCKET, _SO_BINDTODEVICE, b"lo")
                except OSError as exc:
                    log.debug("%s: SO_BINDTODEVICE lo refused (%s); rx sockets not bound to lo", self.bus_name, exc)
            sock.bind(("0.0.0.0", self.port))
            self._rx_options(sock)
        except OSError as exc:
            sock.close()
            raise can.CanInitializationError(f"cannot open receiver on port {self.port}: {exc}") from exc
        return sock

    def _add_rx(self, sock: socket.socket) -> None:
        self._socks.append(sock)
        self._by_fd[sock.fileno()] = sock
        self._joined[sock] = set()
        self._capacity[sock] = self._max_members if self.filtering == "groups" else 1
        if self._epoll is not None:
            self._epoll.register(sock.fileno(), select.EPOLLIN)

    def _remove_rx(self, sock: socket.socket) -> None:
        self._socks.remove(sock)
        del self._by_fd[sock.fileno()], self._joined[sock], self._capacity[sock]
        if self._epoll is not None:
            self._epoll.unregister(sock.fileno())
        sock.close()

    def _open_tx(self) -> socket.socket:
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, self.hop_limit)
            sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_LOOP, 1)
            sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, socket.inet_aton(self.interface_address))
            # No SO_REUSEADDR: the kernel then hands out a source port no other socket has.
            sock.bind((self.interface_address, 0))
            if self.filtering == "single":
                # The kernel now refuses any other destination, and send() skips address parsing.
                sock.connect((self.group, self.port))
        except OSError as exc:
            sock.close()
            raise can.CanInitializationError(f"cannot open sender for {self.group}:{self.port}: {exc}") from exc
        return sock

    def _join(self, ids: frozenset[int]) -> None:
        """Make the rx sockets members of exactly the groups of ``ids``; ids kept stay where they are."""
        for i in sorted(set(self._member_of) - ids):
            sock = self._member_of.pop(i)
            sock.setsockopt(socket.IPPROTO_IP, socket.IP_DROP_MEMBERSHIP, self._mreqs[i])
            self._joined[sock].discard(i)
        for i in sorted(ids - set(self._member_of)):
            while True:
                sock = next((s for s in self._socks if len(self._joined[s]) < self._capacity[s]), None)
                if sock is None:
                    sock = self._open_rx_groups()
                    self._add_rx(sock)
                try:
                    sock.setsockopt(socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP, self._mreqs[i])
                except OSError as exc:
                    # ENOBUFS: the socket is full although /proc said otherwise; use another one.
                    if exc.errno == errno.ENOBUFS and self._joined[sock]:
                        self._capacity[sock] = len(self._joined[sock])
                        continue
                    raise can.CanInitializationError(
                        f"cannot join {self._dests[i][0]}:{self.port} (id 0x{i:03X}): {exc}"
                    ) from exc
                break
            self._joined[sock].add(i)
            self._member_of[i] = sock
        for sock in [s for s in self._socks if not self._joined[s]]:
            self._remove_rx(sock)

    # -- BusABC ------------------------------------------------------------------------------------------

    @property
    def stats(self) -> BusStats:
        return BusStats(self.frames_sent, self.frames_received, self.echoes_dropped, self.bad_datagrams)

    @property
    def rx_sockets(self) -> tuple[socket.socket, ...]:
        return tuple(self._socks)

    @property
    def accepted(self) -> frozenset[int] | None:
        """Standard ids whose groups this bus has joined (groups mode), None in single mode."""
        return frozenset(self._member_of) if self.filtering == "groups" else None

    def set_filters(self, filters: CanFilters | None = None) -> None:
        if self.filtering == "groups" and not filters:
            raise ValueError(NEED_FILTERS)  # checked before BusABC replaces the current filters
        super().set_filters(filters)

    def _apply_filters(self, filters: CanFilters | None) -> None:
        if self.filtering != "groups":
            raise NotImplementedError  # single mode: BusABC filters in Python
        if not filters:
            raise ValueError(NEED_FILTERS)
        self._join(accepted_ids(filters))

    def send(self, msg: Message, timeout: float | None = None) -> None:
        if msg.is_fd and self._can_protocol is not CanProtocol.CAN_FD:
            raise can.CanOperationError("cannot send a CAN FD frame on a bus opened with fd=False")
        if self.filtering == "groups" and (msg.is_extended_id or not 0 <= msg.arbitration_id < STANDARD_IDS):
            raise can.CanOperationError(
                f"groups filtering carries standard 11-bit ids only, got 0x{msg.arbitration_id:X} "
                f"(is_extended_id={msg.is_extended_id})"
            )
        data = pack_frame(msg)
        tx = self._tx
        assert tx is not None
        if timeout != self._last_send_timeout:
            self._last_send_timeout = timeout
            tx.settimeout(timeout)
        try:
            if self.filtering == "groups":
                n = tx.sendto(data, self._dests[msg.arbitration_id])
            else:
                n = tx.send(data)
            if n < len(data):
                raise TimeoutError
        except TimeoutError:
            raise can.CanTimeoutError(f"send to {self.group}:{self.port} timed out") from None
        except OSError as exc:
            raise can.CanOperationError(f"send to {self.group}:{self.port} failed: {exc}") from exc
        self.frames_sent += 1

    def _ready(self) -> socket.socket | None:
        """The rx socket holding the oldest queued datagram (or the only socket); None if none has one."""
        socks = self._socks
        if len(socks) == 1:
            return socks[0]  # reading it tells
        if not socks:
            return None
        assert self._epoll is not None
        events = self._epoll.poll(0)
        if len(events) <= 1:
            return self._by_fd[events[0][0]] if events else None
        # Several sockets have datagrams: take the one the kernel received first, as one socket's queue
        # would have ordered them. Peeking leaves it queued, so fileno() stays readable while it is.
        best, best_stamp = None, _NO_STAMP
        for fd, _ in events:
            sock = self._by_fd[fd]
            try:
                _, ancillary, _, _ = sock.recvmsg(0, _ANCILLARY, socket.MSG_PEEK)
            except BlockingIOError:
                continue
            stamp = _stamp(ancillary)
            if best is None or stamp < best_stamp:
                best, best_stamp = sock, stamp
        return best

    def _wait(self, wait: float | None) -> bool:
        try:
            if self._epoll is not None:
                return bool(self._epoll.poll(-1 if wait is None else wait, 1))
            ready, _, _ = select.select(self._socks, [], [], wait)
            return bool(ready)
        except OSError as exc:
            raise can.CanOperationError(f"waiting on {self.group}:{self.port} failed: {exc}") from exc

    def _recv_internal(self, timeout: float | None) -> tuple[Message | None, bool]:
        # Loop here rather than returning None per skipped datagram: with timeout=0 BusABC.recv would
        # otherwise give up on a real frame queued behind an echo. In groups mode a frame of a group this
        # bus is a member of is already filtered (the kernel did it); after set_filters a socket may still
        # hold frames of ids just dropped, and those go through BusABC's check.
        socks = self._socks
        if timeout == 0.0 and len(socks) == 1:
            # The receive loop's common call: one socket, nothing to wait for.
            sock = socks[0]
            while True:
                try:
                    data, ancillary, flags, addr = sock.recvmsg(_MAX_DATAGRAM, _ANCILLARY)
                except BlockingIOError:
                    return None, False
                except OSError as exc:
                    raise can.CanOperationError(f"receive on {self.group}:{self.port} failed: {exc}") from exc
                msg = self._accept(data, ancillary, flags, addr)
                if msg is not None:
                    return msg, msg.arbitration_id in self._member_of
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            sock = self._ready()
            if sock is not None:
                try:
                    data, ancillary, flags, addr = sock.recvmsg(_MAX_DATAGRAM, _ANCILLARY)
                except BlockingIOError:
                    pass
                except OSError as exc:
                    raise can.CanOperationError(f"receive on {self.group}:{self.port} failed: {exc}") from exc
                else:
                    msg = self._accept(data, ancillary, flags, addr)
                    if msg is not None:
                        return msg, msg.arbitration_id in self._member_of
                    continue
            wait = None if deadline is None else deadline - time.monotonic()
            if wait is not None and wait <= 0:
                return None, False
            if not self._wait(wait):
                return None, False

    def _accept(
        self, data: bytes, ancillary: list[tuple[int, int, bytes]], flags: int, addr: tuple[str, int]
    ) -> Message | None:
        own = addr == self.source_address
        if own and not self._receive_own:
            self.echoes_dropped += 1
            return None
        if flags & socket.MSG_TRUNC:
            return self._bad(addr, "truncated datagram")
        if ancillary and ancillary[0][1] == _SO_TIMESTAMPNS:
            sec, nsec = _TIMESPEC.unpack(ancillary[0][2])
            timestamp = sec + nsec * 1e-9
        else:
            sec, nsec = _stamp(ancillary)
            timestamp = time.time() if (sec, nsec) == _NO_STAMP else sec + nsec * 1e-9
        try:
            msg = unpack_frame(data, timestamp, self.bus_name)
        except ValueError as exc:
            return self._bad(addr, f"not a frame ({exc})")
        if msg.is_fd and self._can_protocol is not CanProtocol.CAN_FD:
            return self._bad(addr, "CAN FD frame on a classic bus")
        if own:
            msg.is_rx = False
        else:
            self.frames_received += 1
        return msg

    def _bad(self, addr: tuple[str, int], why: str) -> None:
        self.bad_datagrams += 1
        if self.bad_datagrams <= _WARN_FIRST or self.bad_datagrams % 1000 == 0:
            log.warning("%s: skipped datagram %d from %s:%d: %s", self.bus_name, self.bad_datagrams, *addr, why)
        return None

    def fileno(self) -> int:
        """Readable when a datagram is queued: the rx socket (single mode) or an epoll fd over all of them
        (groups mode; the same fd for the bus's lifetime, whatever ``set_filters`` does). -1 once shut down."""
        if self._epoll is not None:
            return -1 if self._epoll.closed else self._epoll.fileno()
        return self._socks[0].fileno() if self._socks else -1

    def _close_all(self) -> None:
        for sock in [*self._socks, self._tx]:
            if sock is None:
                continue
            try:
                sock.close()
            except OSError as exc:
                log.error("closing %s socket: %s", self.bus_name, exc)
        self._socks.clear()
        self._by_fd.clear()
        self._joined.clear()
        self._member_of.clear()
        if self._epoll is not None:
            self._epoll.close()

    def shutdown(self) -> None:
        super().shutdown()
        self._close_all()

    @staticmethod
    def _detect_available_configs() -> list[AutoDetectedConfig]:
        return [{"interface": "udp_loopback", "channel": DEFAULT_GROUP}]


def pack_frame(msg: Message) -> bytes:
    """A Message in SocketCAN's layout: 16 bytes (can_frame) or 72 (canfd_frame)."""
    can_id = msg.arbitration_id
    if msg.is_extended_id:
        can_id |= _EFF_FLAG
    if msg.is_remote_frame:
        can_id |= _RTR_FLAG
    if msg.is_error_frame:
        can_id |= _ERR_FLAG
    data = bytes(msg.data)
    if msg.is_fd:
        flags = _CANFD_FDF | (_CANFD_BRS if msg.bitrate_switch else 0)
        if msg.error_state_indicator:
            flags |= _CANFD_ESI
        return _FD.pack(can_id, len(data), flags, 0, 0, data)
    return _CLASSIC.pack(can_id, msg.dlc if msg.is_remote_frame else len(data), 0, 0, 0, data)


def unpack_frame(raw: bytes, timestamp: float, channel: str | None = None) -> Message:
    """The inverse of `pack_frame`; ValueError if the datagram is not a frame."""
    n = len(raw)
    if n == CANFD_MTU:
        can_id, length, flags, _, _, data = _FD.unpack(raw)
        if length not in _FD_LENGTHS:
            raise ValueError(f"CAN FD length {length}")
        is_fd = True
    elif n == CAN_MTU:
        can_id, length, flags, _, _, data = _CLASSIC.unpack(raw)
        if length > 8:
            raise ValueError(f"classic CAN length {length}")
        is_fd, flags = False, 0
    else:
        raise ValueError(f"{n} bytes, neither {CAN_MTU} nor {CANFD_MTU}")
    if not can_id & 0xE0000000 and not flags & _CANFD_ESI:
        # A plain data frame (every frame the stack sends): fewer arguments, less time.
        return Message(timestamp=timestamp, arbitration_id=can_id, is_extended_id=False, dlc=length,
                       data=data[:length], is_fd=is_fd, bitrate_switch=bool(flags & _CANFD_BRS), channel=channel,
                       check=False)
    extended = bool(can_id & _EFF_FLAG)
    remote = bool(can_id & _RTR_FLAG)
    return Message(
        timestamp=timestamp,
        arbitration_id=can_id & (_EFF_MASK if extended else 0x7FF),
        is_extended_id=extended,
        is_remote_frame=remote,
        is_error_frame=bool(can_id & _ERR_FLAG),
        dlc=length,
        data=b"" if remote else data[:length],
        is_fd=is_fd,
        bitrate_switch=bool(flags & _CANFD_BRS),
        error_state_indicator=bool(flags & _CANFD_ESI),
        channel=channel,
        check=False,
    )
