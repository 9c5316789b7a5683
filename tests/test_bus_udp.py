"""udp_loopback: frames cross processes in order, echoes are dropped exactly, strays are counted and
skipped, and the sockets really are confined to 127.0.0.1 with TTL 0, in both filtering modes
("single": one group per bus; "groups": one group per CAN id, see tests/test_bus_filters.py)."""

from __future__ import annotations

import json
import os
import socket
import struct
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import can
import pytest

from hil.bus.codec import Codec
from hil.bus.udp_loopback import RCVBUF_BYTES, LoopbackMulticastBus, accept_ids

pytestmark = pytest.mark.usefixtures("private_netns")

GROUP = "239.74.0.1"
MODES = pytest.mark.parametrize("mode", ["single", "groups"])
_SO_BINDTODEVICE = getattr(socket, "SO_BINDTODEVICE", 25)
_IP_MULTICAST_ALL = getattr(socket, "IP_MULTICAST_ALL", 49)

PEER = textwrap.dedent(
    """
    import dataclasses, json, sys
    import can
    from hil.bus.udp_loopback import accept_ids
    port, n, mode, ids = int(sys.argv[1]), int(sys.argv[2]), sys.argv[3], json.loads(sys.argv[4])
    filters = accept_ids(ids) if mode == "groups" else None
    bus = can.Bus(interface="udp_loopback", channel="239.74.0.1", port=port, fd=True, bus_name="peer",
                  filtering=mode, can_filters=filters)
    print("READY", flush=True)
    got = []
    while len(got) < n:
        m = bus.recv(5.0)
        if m is None:
            break
        got.append([m.arbitration_id, m.data.hex(), m.is_fd, m.bitrate_switch, m.is_rx])
    for i in range(n):
        data = bytes((i + k) & 0xFF for k in range(48))
        bus.send(can.Message(arbitration_id=0x581, data=data, is_fd=True, bitrate_switch=True,
                             is_extended_id=False))
    while bus.recv(0.3) is not None:  # reads (and drops) our own echoes; nothing else may arrive
        got.append("unexpected")
    print(json.dumps({"got": got, "stats": dataclasses.asdict(bus.stats)}), flush=True)
    bus.shutdown()
    """
)


def _bus(port: int, mode: str = "single", ids: tuple[int, ...] = (), **kw: object) -> LoopbackMulticastBus:
    if mode == "groups":
        kw.setdefault("can_filters", accept_ids(ids))
    return LoopbackMulticastBus(channel=kw.pop("channel", GROUP), port=port, filtering=mode, **kw)  # type: ignore[arg-type]


def _std(arbitration_id: int, data: bytes = bytes(8), **kw: object) -> can.Message:
    return can.Message(arbitration_id=arbitration_id, data=data, is_extended_id=False, **kw)  # type: ignore[arg-type]


@MODES
def test_two_processes_exchange_fd_frames_in_order(mode: str) -> None:
    n, port = 150, 45001 if mode == "single" else 45011
    codec = Codec()
    # Both accept both ids, so each also gets its own echoes back from the kernel (and drops them).
    ids = (codec.frame_id("SETPOINT_J1"), 0x581)
    with _bus(port, mode, ids) as bus:
        peer = subprocess.Popen(
            [sys.executable, "-c", PEER, str(port), str(n), mode, json.dumps(ids)], stdout=subprocess.PIPE, text=True
        )
        try:
            assert peer.stdout is not None
            assert peer.stdout.readline().strip() == "READY"
            sent = []
            for i in range(n):
                msg = codec.encode("SETPOINT_J1", {"cycle": i, "q_d": i / 100, "qd_d": -1.0, "qdd_d": 2.5})
                bus.send(msg)
                sent.append([msg.arbitration_id, msg.data.hex(), True, True, True])
            back = [bus.recv(5.0) for _ in range(n)]
            assert bus.recv(0.3) is None
            report = json.loads(peer.stdout.readline())
            assert peer.wait(10) == 0
        finally:
            peer.kill()
        assert report["got"] == sent  # 16-byte FD frames intact, in order, BRS kept
        assert report["stats"] == {"frames_sent": n, "frames_received": n, "echoes_dropped": n, "bad_datagrams": 0}
        assert all(m is not None for m in back)
        assert [bytes(m.data) for m in back] == [bytes((i + k) & 0xFF for k in range(48)) for i in range(n)]
        assert all(m.is_fd and m.bitrate_switch and m.dlc == 48 and m.channel == GROUP + f":{port}" for m in back)
        assert bus.stats.echoes_dropped == n and bus.stats.frames_received == n
        assert abs(back[-1].timestamp - time.time()) < 5  # kernel receive timestamp, wall clock


def _stray_sender() -> socket.socket:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, socket.inet_aton("127.0.0.1"))
    s.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, 0)
    return s


@MODES
def test_stray_datagrams_are_counted_and_skipped(mode: str) -> None:
    port = 45002 if mode == "single" else 45012
    strays = [
        b"\xffnot a frame at all",  # neither 16 (can_frame) nor 72 (canfd_frame) bytes
        struct.pack("<IBBBB8s", 0x20, 9, 0, 0, 0, bytes(8)),  # a classic frame claiming 9 bytes
        struct.pack("<IBBBB64s", 0x20, 13, 0x05, 0, 0, bytes(64)),  # an FD length that no DLC gives
        bytes(73),  # one byte too many for an FD frame
    ]
    dest = GROUP if mode == "single" else "239.74.0.32"  # groups: the group of id 0x20
    with _bus(port, mode, (0x20,)) as rx, _bus(port, mode, (0x21,)) as tx, _stray_sender() as raw:
        for data in strays:
            raw.sendto(data, (dest, port))
        tx.send(_std(0x20, b"\1\0\0\0", is_fd=True))
        got = rx.recv(2.0)
        assert got is not None and got.arbitration_id == 0x20
        assert rx.bad_datagrams == len(strays) and rx.stats.frames_received == 1


@MODES
def test_recv_timeout_zero_sees_frame_behind_echo(mode: str) -> None:
    port = 45003 if mode == "single" else 45013
    with _bus(port, mode, (0x10, 0x11)) as a, _bus(port, mode, (0x10, 0x11)) as b:
        b.send(_std(0x11))
        a.send(_std(0x10))
        time.sleep(0.05)
        got = b.recv(0)  # b's queue: own echo of 0x11, then 0x10; one non-blocking call must return 0x10
        assert got is not None and got.arbitration_id == 0x10
        assert b.recv(0) is None and b.echoes_dropped == 1


def _assert_tx_confined(tx: socket.socket) -> None:
    assert tx.getsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL) == 0
    assert tx.getsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, 4) == socket.inet_aton("127.0.0.1")
    assert tx.getsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_LOOP) == 1
    assert tx.getsockname()[0] == "127.0.0.1" and tx.family == socket.AF_INET


def _assert_rcvbuf(bus: LoopbackMulticastBus, rx: socket.socket) -> None:
    # Linux reports twice the request; without root net.core.rmem_max caps the request.
    cap = RCVBUF_BYTES if os.geteuid() == 0 else int(Path("/proc/sys/net/core/rmem_max").read_text())
    assert rx.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF) == bus.rcvbuf_bytes >= 2 * min(RCVBUF_BYTES, cap)


def test_socket_options_confine_to_loopback() -> None:
    port = 45004
    with _bus(port) as bus:
        tx, (rx,) = bus._tx, bus.rx_sockets
        assert tx is not None
        _assert_tx_confined(tx)
        assert tx.getpeername() == (GROUP, port)
        assert rx.family == socket.AF_INET and rx.getsockname() == (GROUP, port)
        assert bus.fileno() == rx.fileno() and bus.accepted is None
        _assert_rcvbuf(bus, rx)
        assert _igmp_devices(GROUP) == ["lo"]  # joined on lo and nowhere else


def test_socket_options_confine_to_loopback_groups() -> None:
    port = 45014
    # Groups of a bus of its own (239.201.x.y): the stack tests running beside this one in the same
    # namespace join the default bus's groups, and /proc/net/igmp lists groups, not ports.
    with _bus(port, "groups", (0x20, 0x101), channel="239.201.0.1") as bus:
        tx, (rx,) = bus._tx, bus.rx_sockets
        assert tx is not None
        _assert_tx_confined(tx)
        with pytest.raises(OSError):
            tx.getpeername()  # unconnected: every frame goes to its id's group
        assert rx.getsockname() == ("0.0.0.0", port)
        assert rx.getsockopt(socket.IPPROTO_IP, _IP_MULTICAST_ALL) == 0
        assert rx.getsockopt(socket.SOL_SOCKET, _SO_BINDTODEVICE, 16).rstrip(b"\0") == b"lo"
        _assert_rcvbuf(bus, rx)
        assert _igmp_devices("239.201.0.32") == _igmp_devices("239.201.1.1") == ["lo"]
        assert _igmp_devices("239.201.0.48") == []


def _igmp_devices(group: str) -> list[str]:
    """Devices whose /proc/net/igmp entry (this network namespace) lists ``group``."""
    needle = f"{struct.unpack('=I', socket.inet_aton(group))[0]:08X}"
    devices, current = [], None
    with open("/proc/net/igmp") as f:
        for line in f.readlines()[1:]:
            if not line.startswith(("\t", " ")):
                current = line.split()[1]
            elif line.split()[0] == needle and current is not None:
                devices.append(current)
    return devices


def test_groups_sharing_a_port_stay_apart() -> None:
    port = 45005
    with (
        _bus(port, channel="239.74.0.61") as a,
        _bus(port, channel="239.74.0.62") as b,
        _bus(port, channel="239.74.0.61") as c,
    ):
        a.send(_std(0x30, bytes(4)))
        assert c.recv(1.0) is not None
        assert b.recv(0.2) is None


def test_group_blocks_sharing_a_port_stay_apart() -> None:
    port = 45015
    with (
        _bus(port, "groups", (0x30,), channel="239.74.0.1") as a,
        _bus(port, "groups", (0x30,), channel="239.75.0.1") as b,
        _bus(port, "groups", (0x30,), channel="239.74.9.9") as c,  # same A.B: same bus
    ):
        a.send(_std(0x30, bytes(4)))
        assert c.recv(1.0) is not None
        assert b.recv(0.2) is None


@MODES
def test_receive_own_messages_marks_tx(mode: str) -> None:
    with _bus(45006 if mode == "single" else 45016, mode, (0x12,), receive_own_messages=True) as bus:
        bus.send(_std(0x12, b"\1"))
        got = bus.recv(1.0)
        assert got is not None and got.is_rx is False and bus.echoes_dropped == 0


@MODES
def test_classic_bus_rejects_fd(mode: str) -> None:
    port = 45007 if mode == "single" else 45017
    with _bus(port, mode, (1, 2), fd=False) as classic, _bus(port, mode, (3,)) as fd_bus:
        with pytest.raises(can.CanOperationError):
            classic.send(_std(1, bytes(12), is_fd=True))
        fd_bus.send(_std(1, bytes(12), is_fd=True))
        fd_bus.send(_std(2))
        got = classic.recv(1.0)
        assert got is not None and got.arbitration_id == 2 and classic.bad_datagrams == 1


@pytest.mark.parametrize(
    ("kw", "needle"),
    [
        ({"hop_limit": 1}, "hop_limit"),
        ({"channel": "ff15::1"}, "IPv4 multicast"),
        ({"channel": "127.0.0.1"}, "IPv4 multicast"),
        ({"interface_address": "::1"}, "IPv4"),
        ({"filtering": "bogus"}, "filtering"),
        ({"filtering": "groups"}, "groups filtering needs can_filters: the ids this node accepts"),
        ({"filtering": "groups", "can_filters": []}, "groups filtering needs can_filters"),
        ({"filtering": "groups", "can_filters": [{"can_id": 1}]}, "can_mask"),
        ({"filtering": "groups", "can_filters": accept_ids([1]), "channel": "224.1.0.1"}, "239.0.0.0/8"),
    ],
)
def test_rejects_unsafe_configuration(kw: dict, needle: str) -> None:
    with pytest.raises(ValueError, match=needle):
        LoopbackMulticastBus(port=45008, **{"channel": GROUP, "filtering": "single", **kw})


def test_groups_mode_sends_standard_ids_only() -> None:
    with _bus(45018, "groups", (1,)) as bus:
        with pytest.raises(can.CanOperationError, match="11-bit"):
            bus.send(can.Message(arbitration_id=0x20, data=b"", is_extended_id=True))
        with pytest.raises(can.CanOperationError, match="11-bit"):
            bus.send(_std(0x800))
        assert bus.frames_sent == 0


def test_entry_point() -> None:
    with can.Bus(interface="udp_loopback", channel=GROUP, port=45009, fd=True, filtering="single") as bus:
        assert isinstance(bus, LoopbackMulticastBus)
        assert bus.protocol is can.CanProtocol.CAN_FD
    with can.Bus(interface="udp_loopback", channel=GROUP, port=45009, can_filters=accept_ids([5])) as bus:
        assert isinstance(bus, LoopbackMulticastBus) and bus.filtering == "groups" and bus.accepted == {5}
