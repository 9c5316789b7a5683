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

import array
import fcntl
import socket
import struct
import termios
from collections import deque
from collections.abc import Callable

import can

from hil.bus import mmsg
from hil.bus import udp_loopback as udp
from hil.bus.codec import FrameError

_HEADER = struct.Struct("<IB")  # can_id, len: the start of both layouts
_TIMESPEC = struct.Struct("@ll")
_ANCILLARY = socket.CMSG_SPACE(_TIMESPEC.size)
_SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35)
_DONTWAIT = socket.MSG_DONTWAIT
_FIONREAD = termios.FIONREAD
_FLAGS = 0xE0000000  # EFF, RTR, ERR: none of them on the stack's frames
_PACK_FD, _PACK_CLASSIC = udp._FD.pack, udp._CLASSIC.pack
_FDF, _FDF_BRS = udp._CANFD_FDF, udp._CANFD_FDF | udp._CANFD_BRS

BATCH_SLOTS = 32  # datagrams one recvmmsg takes: a cycle's burst in one call, the tap's 10 ms in a few
_HAVE_MMSG = mmsg.available()

# (can_id, payload, kernel receive time on the wall clock) or None when nothing is queued.
Received = tuple[int, bytes, float] | None


class Port:
    """Raw frame I/O on one bus: `recv()` never blocks; `send(can_id, data, fd, brs)`.

    A bus whose accepted ids span several sockets (udp_loopback joins at most
    igmp_max_memberships groups on one) is read a batch at a time: everything its sockets
    hold, in kernel arrival order (receive timestamps), as the bus's own merge does, without
    its MSG_PEEK of every socket for every frame.
    """

    def __init__(self, bus: can.BusABC, rx: tuple[socket.socket, ...], send: Callable[[bytes, int], None],
                 own: tuple | None, sendto: tuple[Callable[[bytes, tuple], int], list[tuple]] | None = None) -> None:
        self.bus = bus
        self.rx = rx
        self._one = rx[0] if len(rx) == 1 else None
        self._batch: deque[tuple[bytes, float, int]] = deque()
        self._send = send
        self._sendto = sendto  # udp groups: the socket's sendto and each id's group address
        self._own = own  # the source address of our own datagrams (udp), whose echoes are dropped
        # UDP sockets answer FIONREAD (the next datagram's length); SocketCAN's raw sockets need not.
        self._ask = fcntl.ioctl if own is not None and self._one is not None else None
        self._fd = rx[0].fileno() if rx else -1
        self._queued = array.array("i", [0])
        # UDP: each socket's queue in one recvmmsg (`hil.bus.mmsg`), for the readers of bursts.
        self.batches = tuple(mmsg.Batch(s, BATCH_SLOTS) for s in rx) if own is not None and _HAVE_MMSG else None
        self._own8 = mmsg.sockaddr(*own) if own is not None else b""
        self.sent = 0
        self.received = 0
        self.dropped = 0  # echoes, and frames that are not the stack's (error, remote, extended, short)

    def recv(self) -> Received:
        """The next data frame with an 11-bit id: (can_id, payload, kernel receive time). The 2 ms path
        reads with `recv_all`; this is the same, one frame at a time."""
        while (got := self.recv_raw()) is not None:
            raw, ts, _ = got
            can_id, length = _HEADER.unpack_from(raw)
            if can_id & _FLAGS or length > len(raw) - 8:
                self.dropped += 1
                continue
            self.received += 1
            return can_id, raw[8 : 8 + length], ts
        return None

    def recv_all(self) -> list[tuple[int, bytes, float]]:
        """Every data frame queued now, as `recv` gives them one at a time, in one list (one call a wake-up)."""
        one = self._one
        if one is None:
            out = []
            while (rx := self.recv()) is not None:
                out.append(rx)
            return out
        own, out, queued, fd, ask = self._own, [], self._queued, self._fd, self._ask
        append = out.append
        while True:
            try:
                raw, anc, _, addr = one.recvmsg(udp.CANFD_MTU, _ANCILLARY, _DONTWAIT)
            except BlockingIOError:
                return out
            if addr == own or len(raw) < 8:
                self.dropped += 1
                continue
            if anc and anc[0][1] == _SO_TIMESTAMPNS:
                sec, nsec = _TIMESPEC.unpack(anc[0][2])
                ts = sec + nsec * 1e-9
            else:
                ts = _stamp(anc)
            can_id, length = _HEADER.unpack_from(raw)
            if can_id & _FLAGS or length > len(raw) - 8:
                self.dropped += 1
                continue
            self.received += 1
            append((can_id, raw[8 : 8 + length], ts))
            # A UDP socket says how long its next datagram is (0: none queued): cheaper than the
            # BlockingIOError of a read that finds nothing. A zero-length datagram reads as none
            # here, and the next call's first read takes it off.
            if ask is not None:
                ask(fd, _FIONREAD, queued, True)
                if not queued[0]:
                    return out

    def recv_raw(self) -> tuple[bytes, float, int] | None:
        """The next datagram as the wire carries it (SocketCAN's can_frame or canfd_frame), its kernel
        receive time and recvmsg's flags (SocketCAN: MSG_DONTROUTE on a frame sent from this host),
        whatever its frame flags; None when nothing is queued. Own echoes are dropped."""
        if self._one is not None:
            return self._read(self._one)
        batch = self._batch
        if not batch:
            got = []
            for sock in self.rx:
                while (d := self._read(sock)) is not None:
                    got.append(d)
            if not got:
                return None
            got.sort(key=_by_time)
            batch.extend(got)
        return batch.popleft()

    def read_all(self, most: int | None = None) -> list[tuple[bytes, float, int]]:
        """Everything queued (at most `most`), as `recv_raw` gives it one at a time, in one list."""
        if self.batches is not None:
            return self._read_batches(most)
        if self._one is None or self._batch:
            out = []
            while (most is None or len(out) < most) and (d := self.recv_raw()) is not None:
                out.append(d)
            return out
        sock, own, out = self._one, self._own, []
        append = out.append
        while most is None or len(out) < most:
            try:
                raw, anc, flags, addr = sock.recvmsg(udp.CANFD_MTU, _ANCILLARY, _DONTWAIT)
            except BlockingIOError:
                break
            if addr == own or len(raw) < 8:
                self.dropped += 1
                continue
            if anc and anc[0][1] == _SO_TIMESTAMPNS:
                sec, nsec = _TIMESPEC.unpack(anc[0][2])
                append((raw, sec + nsec * 1e-9, flags))
            else:
                append((raw, _stamp(anc), flags))
        return out

    def _read_batches(self, most: int | None) -> list[tuple[bytes, float, int]]:
        """`read_all` by recvmmsg: every socket's queue, merged by receive time where there are several."""
        queue = self._batch
        if not queue:
            got: list[tuple[bytes, float, int]] = []
            for b in self.batches:  # type: ignore[union-attr]
                while self._take(b, got) == b.slots:
                    pass
            if len(self.batches) > 1:  # type: ignore[arg-type]
                got.sort(key=_by_time)
            if most is None or len(got) <= most:
                return got
            queue.extend(got)
        return [queue.popleft() for _ in range(min(len(queue), most if most is not None else len(queue)))]

    def _take(self, b: mmsg.Batch, out: list[tuple[bytes, float, int]]) -> int:
        """One recvmmsg on batch b: its datagrams appended to `out` as (frame, kernel receive time, flags),
        own echoes and runts dropped; how many slots it filled."""
        n = b.read()
        unpack, area, stride, sizes, own, frame = mmsg.SLOT.unpack_from, b.area, b.stride, b.sizes, self._own8, b.frame
        for i in range(n):
            src, _, kind, sec, nsec, _, _, _ = unpack(area, i * stride)
            if src == own or sizes[i] < 8:
                self.dropped += 1
                continue
            out.append((frame(i), sec + nsec * 1e-9 if kind == _SO_TIMESTAMPNS else 0.0, b.flags[i]))
        return n

    def _read(self, sock: socket.socket) -> tuple[bytes, float, int] | None:
        while True:
            try:
                raw, anc, flags, addr = sock.recvmsg(udp.CANFD_MTU, _ANCILLARY, _DONTWAIT)
            except BlockingIOError:
                return None
            if addr == self._own or len(raw) < 8:
                self.dropped += 1
                continue
            return raw, _stamp(anc), flags

    def emitter(self, can_id: int, fd: bool, brs: bool, pack: Callable[[tuple], bytes],
                refused: Callable[[FrameError], None]) -> Callable[[tuple], None]:
        """A function that packs one frame of `can_id` (`pack`: the DBC's, raising FrameError, which goes to
        `refused`) and sends it as `send` does, with everything it needs bound once: what a node sends every
        cycle pays no lookups and one Python call."""
        frame = _PACK_FD if fd else _PACK_CLASSIC
        flags = (_FDF_BRS if brs else _FDF) if fd else 0
        if self._sendto is not None:
            sendto, dest = self._sendto[0], self._sendto[1][can_id]
        else:
            send = self._send

            def sendto(raw: bytes, can_id: int) -> None:
                send(raw, can_id)
            dest = can_id

        def emit(f: tuple) -> None:
            try:
                data = pack(f)
            except FrameError as exc:
                return refused(exc)
            try:
                sendto(frame(can_id, len(data), flags, 0, 0, data), dest)
            except OSError as exc:
                raise can.CanOperationError(f"send of id 0x{can_id:03X} failed: {exc}") from exc
            self.sent += 1
        return emit

    def send(self, can_id: int, data: bytes, fd: bool, brs: bool) -> None:
        if fd:
            frame = _PACK_FD(can_id, len(data), _FDF_BRS if brs else _FDF, 0, 0, data)
        else:
            frame = _PACK_CLASSIC(can_id, len(data), 0, 0, 0, data)
        try:
            self._send(frame, can_id)
        except OSError as exc:
            raise can.CanOperationError(f"send of id 0x{can_id:03X} failed: {exc}") from exc
        self.sent += 1


def _stamp(anc: list[tuple[int, int, bytes]]) -> float:
    """The kernel receive time (SO_TIMESTAMPNS, the only ancillary item the sockets ask for), or 0."""
    for level, kind, data in anc:
        if level == socket.SOL_SOCKET and kind == _SO_TIMESTAMPNS:
            sec, nsec = _TIMESPEC.unpack(data)
            return sec + nsec * 1e-9
    return 0.0


def _by_time(d: tuple[bytes, float, int]) -> float:
    return d[1]


def channel_label(bus: can.BusABC, default: str) -> str:
    """The interface column python-can's candump writer gives this bus's frames (the Message's
    `channel`: udp_loopback's bus name, SocketCAN's device), `default` where there is none."""
    ch = bus.bus_name if isinstance(bus, udp.LoopbackMulticastBus) else getattr(bus, "channel", None)
    ch = default if ch is None else ch
    return f"can{ch}" if isinstance(ch, int) or str(ch).isdigit() else str(ch)


def port(bus: can.BusABC) -> Port | None:
    """The fast path of `bus`, or None where only python-can's own recv/send apply."""
    if isinstance(bus, udp.LoopbackMulticastBus):
        socks = bus.rx_sockets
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
        groups = (tx.sendto, bus._dests) if bus.filtering == "groups" else None
        return Port(bus, socks, send, bus.source_address, groups)
    try:
        from can.interfaces.socketcan import SocketcanBus
    except ImportError:  # not Linux
        return None
    if isinstance(bus, SocketcanBus):
        sock = bus.socket

        def send_can(frame: bytes, can_id: int) -> None:
            sock.send(frame)
        return Port(bus, (sock,), send_can, None)
    return None
