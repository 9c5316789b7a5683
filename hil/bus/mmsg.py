"""Every datagram a UDP socket holds, in one system call (Linux `recvmmsg`).

A node woken for a burst of frames (the coprocessor's six joint states, the plant's six
DAC codes, the supervisor's joint states, the tap's 10 ms of traffic) read them one
`recvmsg` at a time, plus a FIONREAD after each to learn whether another was queued:
two system calls a frame. On this project's VM (nested virtualisation) a system call costs
about 1 us warm and several times that cold, so the burst's calls were much of the
node's cycle. `recvmmsg` takes the whole queue at once.

Python's socket module has no `recvmmsg`, so it is called through ctypes on buffers set up
once: no allocation but each frame's payload, and no per-call reset of the message headers
(the kernel writes back only what a datagram with its timestamp and IPv4 source leaves
unchanged; a slot it changed otherwise is reset).

Each slot of `area` is one datagram's source address, ancillary data and frame:

    [0, 16) sockaddr_in   [16, 48) cmsghdr + timespec (SO_TIMESTAMPNS)   [48, 120) canfd_frame
"""

from __future__ import annotations

import ctypes
import ctypes.util
import errno
import socket
import struct

_NAME, _CTL, _DATA, _SLOT = 0, 16, 48, 128
NAME_LEN = 16  # sizeof(struct sockaddr_in)
CTL_LEN = socket.CMSG_SPACE(16)  # one SO_TIMESTAMPNS timespec: 32 on 64-bit Linux
FRAME_LEN = 72  # CANFD_MTU: the longest frame the wire carries
_MMSG = 64  # sizeof(struct mmsghdr) on 64-bit Linux
_IOV = 16  # sizeof(struct iovec)
# struct msghdr: name, namelen, iov, iovlen, control, controllen, flags; then mmsghdr's msg_len.
_HDR = struct.Struct("=QI4xQQQQi4xI4x")
# What the kernel writes back into one mmsghdr: msg_namelen, msg_controllen, msg_flags, msg_len.
_BACK = "8xI28xQi4xI4x"
# One slot: the source's first 8 bytes (family, port, address), the cmsg's level and type, the
# timestamp, then the frame's can_id, len and flags.
SLOT = struct.Struct("=8s16xiiqqIBB")
_SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35)
_DONTWAIT = socket.MSG_DONTWAIT

_libc: ctypes.CDLL | None = None


def _recvmmsg() -> ctypes._CFuncPtr:  # type: ignore[name-defined]
    global _libc
    if _libc is None:
        _libc = ctypes.CDLL(ctypes.util.find_library("c") or None, use_errno=True)
    f = _libc.recvmmsg
    f.argtypes = [ctypes.c_int, ctypes.c_void_p, ctypes.c_uint, ctypes.c_int, ctypes.c_void_p]
    f.restype = ctypes.c_int
    return f


def available() -> bool:
    """Whether this libc has recvmmsg (glibc and musl on Linux do)."""
    try:
        _recvmmsg()
    except (OSError, AttributeError):
        return False
    return True


def sockaddr(host: str, port: int) -> bytes:
    """The first 8 bytes of a struct sockaddr_in, as `SLOT` gives a datagram's source."""
    return struct.pack("=H", socket.AF_INET) + struct.pack("!H", port) + socket.inet_aton(host)


class Batch:
    """`read()` takes every datagram queued on `sock` (at most `slots`) in one call and returns how many
    slots it filled; `SLOT.unpack_from(area, i * stride)` and `payload(i, n)` read slot i."""

    stride = _SLOT

    def __init__(self, sock: socket.socket, slots: int) -> None:
        self.fd = sock.fileno()
        self.slots = slots
        self.area = ctypes.create_string_buffer(slots * _SLOT)
        self._iov = ctypes.create_string_buffer(slots * _IOV)
        self._msgs = ctypes.create_string_buffer(slots * _MMSG)
        self._call = _recvmmsg()
        self._back = struct.Struct("=" + _BACK * slots).unpack_from
        self.view = memoryview(self.area).cast("B")
        base = ctypes.addressof(self.area)
        for i in range(slots):
            struct.pack_into("=QQ", self._iov, i * _IOV, base + i * _SLOT + _DATA, FRAME_LEN)
            self._reset(i)
        self._msgs_at = ctypes.addressof(self._msgs)
        # Each filled slot's datagram length and recvmsg flags, by the last read.
        self.sizes: list[int] = [0] * slots
        self.flags: list[int] = [0] * slots

    def _reset(self, i: int) -> None:
        base, iov = ctypes.addressof(self.area), ctypes.addressof(self._iov)
        _HDR.pack_into(self._msgs, i * _MMSG, base + i * _SLOT + _NAME, NAME_LEN, iov + i * _IOV, 1,
                       base + i * _SLOT + _CTL, CTL_LEN, 0, 0)

    def read(self) -> int:
        n = self._call(self.fd, self._msgs_at, self.slots, _DONTWAIT, None)
        if n <= 0:
            if n < 0:
                err = ctypes.get_errno()
                if err not in (errno.EAGAIN, errno.EINTR):
                    raise OSError(err, f"recvmmsg: {errno.errorcode.get(err, err)}")
            return 0
        back = self._back(self._msgs)
        sizes, flags = self.sizes, self.flags
        for i in range(n):
            namelen, ctllen, flags[i], sizes[i] = back[4 * i : 4 * i + 4]
            if namelen != NAME_LEN or ctllen != CTL_LEN:
                # No timestamp, or not an IPv4 source: this slot reads as unstamped from nowhere, and its
                # header goes back to the full buffers for the next call.
                struct.pack_into("=8s16xii", self.area, i * _SLOT, b"", 0, 0)
                self._reset(i)
        return n

    def payload(self, i: int, length: int) -> bytes:
        o = i * _SLOT + _DATA + 8
        return self.view[o : o + length].tobytes()

    def frame(self, i: int) -> bytes:
        """Slot i's whole datagram, as recvmsg would have returned it."""
        o = i * _SLOT + _DATA
        return self.view[o : o + min(self.sizes[i], FRAME_LEN)].tobytes()
