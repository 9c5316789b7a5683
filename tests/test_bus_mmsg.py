"""`hil.bus.mmsg`: a UDP socket's whole queue in one recvmmsg, slot by slot as recvmsg would give it."""

from __future__ import annotations

import select
import socket
import time
from collections.abc import Iterator

import pytest

from hil.bus import mmsg
from hil.bus import udp_loopback as udp

pytestmark = pytest.mark.skipif(not mmsg.available(), reason="this libc has no recvmmsg")


@pytest.fixture
def pair() -> Iterator[tuple[socket.socket, socket.socket]]:
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
    rx.setsockopt(socket.SOL_SOCKET, udp._SO_TIMESTAMPNS, 1)
    rx.bind(("127.0.0.1", 0))
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    tx.bind(("127.0.0.1", 0))
    tx.connect(rx.getsockname())
    yield rx, tx
    rx.close()
    tx.close()


def _fd_frame(can_id: int, data: bytes) -> bytes:
    return udp._FD.pack(can_id, len(data), udp._CANFD_FDF, 0, 0, data)


def _wait(sock: socket.socket) -> None:
    assert select.select([sock], [], [], 1.0)[0]
    time.sleep(0.005)  # the rest of what was sent is queued too


def _slots(b: mmsg.Batch, n: int) -> list[tuple]:
    return [mmsg.SLOT.unpack_from(b.area, i * b.stride) for i in range(n)]


def test_a_burst_in_one_call_in_order_with_sources_and_receive_times(pair: tuple) -> None:
    rx, tx = pair
    b = mmsg.Batch(rx, 16)
    before = time.time()
    frames = [_fd_frame(0x100 + k, bytes([k]) * (k + 1)) for k in range(7)]
    for f in frames:
        tx.send(f)
    _wait(rx)
    assert b.read() == 7
    after = time.time()
    src = mmsg.sockaddr(*tx.getsockname())
    for k, (source, level, kind, sec, nsec, can_id, length, flags) in enumerate(_slots(b, 7)):
        assert source == src and (level, kind) == (socket.SOL_SOCKET, udp._SO_TIMESTAMPNS)
        assert before <= sec + nsec * 1e-9 <= after
        assert (can_id, length, flags) == (0x100 + k, k + 1, udp._CANFD_FDF)
        assert b.payload(k, length) == bytes([k]) * (k + 1) and b.frame(k) == frames[k]
        assert b.sizes[k] == udp.CANFD_MTU
    assert b.read() == 0  # nothing left, and no error


def test_more_than_its_slots_come_in_turns(pair: tuple) -> None:
    rx, tx = pair
    b = mmsg.Batch(rx, 4)
    for k in range(10):
        tx.send(_fd_frame(k, b"x"))
    _wait(rx)
    got = []
    while n := b.read():
        got += [s[5] for s in _slots(b, n)]
    assert got == list(range(10))


def test_a_runt_and_an_unstamped_datagram(pair: tuple) -> None:
    rx, tx = pair
    b = mmsg.Batch(rx, 8)
    tx.send(b"abc")  # not a frame: its size says so
    _wait(rx)
    assert b.read() == 1 and b.sizes[0] == 3
    # Without timestamps the kernel leaves no ancillary data: the slot reads as unstamped, and its header
    # is set back so that the next datagram's timestamp (once they are on) is read again.
    rx.setsockopt(socket.SOL_SOCKET, udp._SO_TIMESTAMPNS, 0)
    tx.send(_fd_frame(0x7, b"y"))
    _wait(rx)
    assert b.read() == 1 and _slots(b, 1)[0][1:3] == (0, 0)
    rx.setsockopt(socket.SOL_SOCKET, udp._SO_TIMESTAMPNS, 1)
    tx.send(_fd_frame(0x8, b"z"))
    _wait(rx)
    assert b.read() == 1 and _slots(b, 1)[0][2] == udp._SO_TIMESTAMPNS and _slots(b, 1)[0][5] == 0x8
