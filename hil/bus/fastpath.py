"""Frame I/O for the 2 ms path, on an open python-can bus's own socket.

Both buses the stack runs on carry SocketCAN's frame layout: a `socketcan` bus is a
raw CAN socket, and `udp_loopback` sends exactly `struct can_frame` / `canfd_frame`
in its datagrams. So once python-can has opened a bus (its socket, its acceptance
filters in the kernel, its FD mode), a node's frames can be read and written on
that socket with one `struct` call, without building a `can.Message` for each:
measured here, a wake-up that reads one frame and answers one costs about 14 us of
CPU this way against 35 us through `Bus.recv`/`Bus.send`.

`port(bus)` gives this fast path for the buses that have it and None for any other
python-can interface, which the shell then drives through `recv`/`send` as usual:
the same node code runs on every bus python-can opens.
"""

from __future__ import annotations

import socket
import struct
from collections.abc import Callable

import can

from hil.bus import udp_loopback as udp

_HEADER = struct.Struct("<IB")  # can_id, len: the start of both layouts
_TIMESPEC = struct.Struct("@ll")
_ANCILLARY = socket.CMSG_SPACE(_TIMESPEC.size)
_SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35)
_DONTWAIT = socket.MSG_DONTWAIT
_FLAGS = 0xE0000000  # EFF, RTR, ERR: none of them on the stack's frames

# (can_id, payload, kernel receive time on the wall clock) or None when nothing is queued.
Received = tuple[int, bytes, float] | None


class Port:
    """Raw frame I/O on one bus: `recv()` never blocks; `send(can_id, data, fd, brs)`."""

    def __init__(self, bus: can.BusABC, rx: socket.socket | None, send: Callable[[bytes, int], None],
                 own: tuple | None) -> None:
        self.bus = bus
        self.rx = rx
        self._send = send
        self._own = own  # the source address of our own datagrams (udp), whose echoes are dropped
        self.sent = 0
        self.received = 0
        self.dropped = 0  # echoes, and frames that are not the stack's (error, remote, extended, short)

    def recv(self) -> Received:
        rx = self.rx
        if rx is None:
            return None
        while True:
            try:
                raw, anc, _, addr = rx.recvmsg(udp.CANFD_MTU, _ANCILLARY, _DONTWAIT)
            except BlockingIOError:
                return None
            if addr == self._own or len(raw) < 8:
                self.dropped += 1
                continue
            can_id, length = _HEADER.unpack_from(raw)
            if can_id & _FLAGS or length > len(raw) - 8:
                self.dropped += 1
                continue
            ts = 0.0
            for level, kind, data in anc:
                if level == socket.SOL_SOCKET and kind == _SO_TIMESTAMPNS:
                    sec, nsec = _TIMESPEC.unpack(data)
                    ts = sec + nsec * 1e-9
            self.received += 1
            return can_id, raw[8 : 8 + length], ts

    def send(self, can_id: int, data: bytes, fd: bool, brs: bool) -> None:
        if fd:
            frame = udp._FD.pack(can_id, len(data), udp._CANFD_FDF | (udp._CANFD_BRS if brs else 0), 0, 0, data)
        else:
            frame = udp._CLASSIC.pack(can_id, len(data), 0, 0, 0, data)
        try:
            self._send(frame, can_id)
        except OSError as exc:
            raise can.CanOperationError(f"send of id 0x{can_id:03X} failed: {exc}") from exc
        self.sent += 1


def port(bus: can.BusABC) -> Port | None:
    """The fast path of `bus`, or None where only python-can's own recv/send apply."""
    if isinstance(bus, udp.LoopbackMulticastBus):
        socks = bus.rx_sockets
        if len(socks) > 1:
            return None  # frames spread over sockets: their order needs the bus's own merge
        tx = bus._tx
        if tx is None:
            return None
        if bus.filtering == "groups":
            dests = bus._dests

            def send(frame: bytes, can_id: int) -> None:
                tx.sendto(frame, dests[can_id])
        else:
            def send(frame: bytes, can_id: int) -> None:
                tx.send(frame)
        return Port(bus, socks[0] if socks else None, send, bus.source_address)
    try:
        from can.interfaces.socketcan import SocketcanBus
    except ImportError:  # not Linux
        return None
    if isinstance(bus, SocketcanBus):
        sock = bus.socket

        def send_can(frame: bytes, can_id: int) -> None:
            sock.send(frame)
        return Port(bus, sock, send_can, None)
    return None
