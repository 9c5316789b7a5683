"""udp_loopback groups mode: acceptance filters as multicast groups, applied by the kernel.

``python tests/test_bus_filters.py [seconds]`` runs the CPU benchmark instead (groups vs single mode).
"""

from __future__ import annotations

import json
import math
import select
import struct
import subprocess
import sys
import textwrap
import time
from collections.abc import Iterable
from pathlib import Path

import can
import pytest
from can.typechecking import CanFilters

from hil.bus import udp_loopback
from hil.bus.udp_loopback import (
    ACCEPT_ALL,
    ACCEPT_NONE,
    STANDARD_IDS,
    LoopbackMulticastBus,
    accept_ids,
    accepted_ids,
)

ROOT = Path(__file__).resolve().parents[1]


def _bus(port: int, ids: Iterable[int] | CanFilters) -> LoopbackMulticastBus:
    """A groups-mode bus accepting ``ids`` (ints) or given python-can filters (dicts)."""
    ids = list(ids)
    filters = ids if ids and isinstance(ids[0], dict) else accept_ids(ids)  # type: ignore[arg-type]
    return LoopbackMulticastBus(port=port, can_filters=filters)  # type: ignore[arg-type]


def _std(arbitration_id: int, data: bytes = bytes(8)) -> can.Message:
    return can.Message(arbitration_id=arbitration_id, data=data, is_extended_id=False)


def _drain(bus: LoopbackMulticastBus, quiet: float = 0.2) -> list[int]:
    return [m.arbitration_id for m in iter(lambda: bus.recv(quiet), None)]


# -- filter expansion (no sockets) ---------------------------------------------------------------------


@pytest.mark.parametrize(
    ("filters", "ids"),
    [
        (accept_ids([0x20, 0x101]), {0x20, 0x101}),
        ([{"can_id": 0x100, "can_mask": 0x7F0}], set(range(0x100, 0x110))),
        ([{"can_id": 0x123, "can_mask": 0x1FFFFFFF}], {0x123}),  # 29-bit mask: bits above 11 are 0 here
        ([{"can_id": 0x800 | 0x123, "can_mask": 0x1FFFFFFF}], set()),  # needs bit 11: no standard id
        ([{"can_id": 0x123, "can_mask": 0x7FF, "extended": True}], set()),  # no extended frames in groups mode
        ([{"can_id": 0x5, "can_mask": 0x7FF, "extended": False}, {"can_id": 0x5, "can_mask": 0x7FF}], {0x5}),
        ([{"can_id": 0x001, "can_mask": 0x001}], set(range(1, STANDARD_IDS, 2))),
        (ACCEPT_ALL, set(range(STANDARD_IDS))),
        (ACCEPT_NONE, set()),
    ],
)
def test_accepted_ids_expand_filters(filters: list, ids: set[int]) -> None:
    assert accepted_ids(filters) == ids


def test_accept_ids_rejects_non_standard() -> None:
    with pytest.raises(ValueError, match="0x800"):
        accept_ids([0x800])


# -- kernel filtering ----------------------------------------------------------------------------------

RECEIVER = textwrap.dedent(
    """
    import json, sys
    from hil.bus.udp_loopback import LoopbackMulticastBus, accept_ids
    port, ids = int(sys.argv[1]), json.loads(sys.argv[2])
    with LoopbackMulticastBus(port=port, can_filters=accept_ids(ids)) as bus:
        print("READY", flush=True)
        got = []
        while (m := bus.recv(0.5 if got else 5.0)) is not None:
            got.append(m.arbitration_id)
        stats = [bus.frames_received, bus.echoes_dropped, bus.bad_datagrams]
        print(json.dumps({"got": got, "stats": stats}), flush=True)
    """
)


@pytest.mark.usefixtures("private_netns")
def test_each_process_gets_exactly_the_ids_it_accepts() -> None:
    port = 45101
    procs = {
        name: subprocess.Popen(
            [sys.executable, "-c", RECEIVER, str(port), json.dumps(ids)], stdout=subprocess.PIPE, text=True
        )
        for name, ids in (("A", [0x20, 0x101]), ("B", [0x30]))
    }
    try:
        for p in procs.values():
            assert p.stdout is not None and p.stdout.readline().strip() == "READY"
        with _bus(port, ACCEPT_NONE) as sender:
            for i in (0x20, 0x30, 0x101, 0x555, 0x20):
                sender.send(_std(i))
            assert sender.rx_sockets == () and sender.recv(0.05) is None
        reports = {}
        for name, p in procs.items():
            assert p.stdout is not None
            reports[name] = json.loads(p.stdout.readline())
            assert p.wait(10) == 0
    finally:
        for p in procs.values():
            p.kill()
    assert reports["A"] == {"got": [0x20, 0x101, 0x20], "stats": [3, 0, 0]}
    assert reports["B"] == {"got": [0x30], "stats": [1, 0, 0]}


@pytest.mark.usefixtures("private_netns")
def test_nothing_of_other_ids_reaches_the_socket() -> None:
    port = 45102
    with _bus(port, [0x20]) as rx, _bus(port, [0x21]) as tx:
        for i in range(STANDARD_IDS):
            if i != 0x20:
                tx.send(_std(i))
        time.sleep(0.05)
        assert select.select([rx.fileno()], [], [], 0)[0] == []  # the kernel queued nothing for rx
        tx.send(_std(0x20))
        assert select.select([rx.fileno()], [], [], 1.0)[0] == [rx.fileno()]
        assert _drain(rx) == [0x20] and rx.stats.bad_datagrams == rx.stats.echoes_dropped == 0


@pytest.fixture
def twenty_per_socket(monkeypatch: pytest.MonkeyPatch) -> int:
    """The kernel's default of 20 groups a socket (the private namespace raises it to 256), so that
    a bus needs several sockets and their merge is what is tested."""
    monkeypatch.setattr(udp_loopback, "igmp_max_memberships", lambda: 20)
    return 20


@pytest.mark.usefixtures("private_netns")
def test_many_ids_use_several_sockets_behind_one_fd(twenty_per_socket: int) -> None:
    port, limit = 45103, twenty_per_socket
    ids = list(range(0x200, 0x200 + 45))
    with _bus(port, ids) as rx, _bus(port, [0x7FF]) as tx:
        assert rx.accepted == set(ids)
        assert len(rx.rx_sockets) == math.ceil(len(ids) / limit) >= 3
        # Frames hop between sockets; they come back in the order sent (kernel receive timestamps).
        order = [ids[(k * 7) % len(ids)] for k in range(450)]
        assert select.select([rx.fileno()], [], [], 0)[0] == []
        tx.send(_std(order[0]))
        assert select.select([rx.fileno()], [], [], 1.0)[0] == [rx.fileno()]
        for i in order[1:]:
            tx.send(_std(i))
        assert _drain(rx) == order
        assert select.select([rx.fileno()], [], [], 0)[0] == []
        # A frame for the last socket only wakes a selector on the one fd too.
        tx.send(_std(ids[-1]))
        assert select.select([rx.fileno()], [], [], 1.0)[0] == [rx.fileno()]
        assert _drain(rx) == [ids[-1]]


@pytest.mark.usefixtures("private_netns")
def test_echo_dropped_across_sockets() -> None:
    ids = list(range(0x100, 0x100 + 30))
    with _bus(45104, ids) as a, _bus(45104, ids) as b:
        for i in ids:
            a.send(_std(i))
        assert _drain(b) == ids
        assert a.recv(0.2) is None and a.echoes_dropped == len(ids) and a.frames_received == 0


@pytest.mark.usefixtures("private_netns")
def test_accept_all_and_accept_none() -> None:
    port = 45105
    with _bus(port, ACCEPT_ALL) as tap, _bus(port, ACCEPT_NONE) as quiet, _bus(port, [0x7FF]) as tx:
        assert len(tap.accepted or ()) == STANDARD_IDS and len(quiet.rx_sockets) == 0
        for i in (0x000, 0x555, 0x7FF):
            tx.send(_std(i))
        assert _drain(tap) == [0x000, 0x555, 0x7FF]
        assert quiet.recv(0.1) is None and select.select([quiet.fileno()], [], [], 0)[0] == []
        quiet.send(_std(0x123))
        assert _drain(tap) == [0x123]


@pytest.mark.usefixtures("private_netns")
def test_set_filters_rejoins(twenty_per_socket: int) -> None:
    port = 45106
    with _bus(port, [0x20, 0x21]) as rx, _bus(port, ACCEPT_NONE) as tx:
        fd, kept = rx.fileno(), rx.rx_sockets[0]
        rx.set_filters(accept_ids([0x21, 0x22]))
        assert rx.accepted == {0x21, 0x22} and rx.fileno() == fd and rx.rx_sockets == (kept,)
        for i in (0x20, 0x21, 0x22):
            tx.send(_std(i))
        assert _drain(rx) == [0x21, 0x22]
        with pytest.raises(ValueError, match="groups filtering needs can_filters"):
            rx.set_filters(None)
        assert rx.accepted == {0x21, 0x22} and rx.filters == accept_ids([0x21, 0x22])  # unchanged
        rx.set_filters(accept_ids(range(0x300, 0x330)))  # 48 ids: more sockets, old ones gone
        assert len(rx.rx_sockets) == 3
        tx.send(_std(0x21))
        tx.send(_std(0x32F))
        assert _drain(rx) == [0x32F]


@pytest.mark.usefixtures("private_netns")
def test_socket_count_follows_the_limit(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    limit = tmp_path / "igmp_max_memberships"
    limit.write_text("7\n")
    monkeypatch.setattr(udp_loopback, "_IGMP_MAX_MEMBERSHIPS", limit)
    with _bus(45107, range(30)) as rx:
        assert [len(rx._joined[s]) for s in rx.rx_sockets] == [7, 7, 7, 7, 2]
    # A limit read too high (e.g. from another namespace's /proc): ENOBUFS, then the next socket.
    monkeypatch.setattr(udp_loopback, "igmp_max_memberships", lambda: 1000)
    with _bus(45107, range(45)) as rx, _bus(45107, ACCEPT_NONE) as tx:
        real = int(Path("/proc/sys/net/ipv4/igmp_max_memberships").read_text())
        assert len(rx.rx_sockets) == math.ceil(45 / real) and rx.accepted == set(range(45))
        tx.send(_std(44))
        assert _drain(rx) == [44]


def test_fileno_after_shutdown(private_netns: bool) -> None:
    bus = _bus(45108, [1])
    assert bus.fileno() >= 0
    bus.shutdown()
    assert bus.fileno() == -1 and bus.rx_sockets == () and bus.accepted == set()


# -- benchmark: python tests/test_bus_filters.py [seconds] ---------------------------------------------

BENCH_RECEIVER = textwrap.dedent(
    """
    import json, resource, sys, time
    from hil.bus.udp_loopback import LoopbackMulticastBus, accept_ids
    port, mode, ids = int(sys.argv[1]), sys.argv[2], json.loads(sys.argv[3])
    bus = LoopbackMulticastBus(port=port, filtering=mode, can_filters=accept_ids(ids))
    print("READY", flush=True)
    until = float(sys.stdin.readline())  # wall-clock end of the measurement, sent once all are ready
    r0 = resource.getrusage(resource.RUSAGE_SELF)
    n = 0
    while (left := until - time.time()) > 0:
        if bus.recv(left) is not None:
            n += 1
    r1 = resource.getrusage(resource.RUSAGE_SELF)
    print(json.dumps({"n": n, "user": r1.ru_utime - r0.ru_utime, "sys": r1.ru_stime - r0.ru_stime}), flush=True)
    bus.shutdown()
    """
)


def bench(
    mode: str, seconds: float = 2.0, rate: float = 500.0, n_ids: int = 14, receivers: int = 8, spread: bool = False
) -> dict:
    """CPU of ``receivers`` processes (2 ids each) while one sender sends ``n_ids`` ids at ``rate`` Hz.

    ``spread``: the frames of a period go out one by one across it (as from several nodes) rather than
    in one burst, which a single-mode receiver can drain in one wake-up.
    """
    import resource

    port = 45200 if mode == "groups" else 45201
    ids = [0x100 + 0x10 * k for k in range(n_ids)]
    accepts = [[ids[k % n_ids], ids[(k + n_ids // 2) % n_ids]] for k in range(receivers)]
    procs = [
        subprocess.Popen(
            [sys.executable, "-c", BENCH_RECEIVER, str(port), mode, json.dumps(a)],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            text=True,
            cwd=ROOT,
        )
        for a in accepts
    ]
    for p in procs:
        assert p.stdout is not None and p.stdout.readline().strip() == "READY"
    until = time.time() + seconds + 1.0
    for p in procs:
        assert p.stdin is not None
        p.stdin.write(f"{until!r}\n")
        p.stdin.flush()
    bus = LoopbackMulticastBus(port=port, filtering=mode, can_filters=ACCEPT_NONE if mode == "groups" else None)
    msgs = [_std(i, bytes(8)) for i in ids]
    r0 = resource.getrusage(resource.RUSAGE_SELF)
    t0 = time.monotonic()
    ticks = int(seconds * rate)
    slots = n_ids if spread else 1
    for k in range(ticks):
        for j, m in enumerate(msgs):
            bus.send(m)
            if j % (n_ids // slots) == n_ids // slots - 1:
                delay = t0 + (k + (j + 1) / n_ids) / rate - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
    r1 = resource.getrusage(resource.RUSAGE_SELF)
    send_wall = time.monotonic() - t0
    bus.shutdown()
    reports = []
    for p in procs:
        assert p.stdout is not None
        reports.append(json.loads(p.stdout.readline()))
        p.wait(10)
    return {
        "mode": mode,
        "spread": spread,
        "frames_sent": ticks * n_ids,
        "received_per_receiver": [r["n"] for r in reports],
        "receivers_cpu_s": round(sum(r["user"] + r["sys"] for r in reports), 3),
        "receivers_user_s": round(sum(r["user"] for r in reports), 3),
        "receivers_sys_s": round(sum(r["sys"] for r in reports), 3),
        "sender_cpu_s": round(r1.ru_utime - r0.ru_utime + r1.ru_stime - r0.ru_stime, 3),
        "send_wall_s": round(send_wall, 3),
    }


if __name__ == "__main__":
    from hil.bus.netns import enter_private_netns

    print("private netns:", enter_private_netns())
    secs = float(sys.argv[1]) if len(sys.argv) > 1 else 2.0
    for spread in (False, True):
        for mode in ("single", "groups", "single", "groups"):
            print(json.dumps(bench(mode, secs, spread=spread)), flush=True)


@pytest.mark.usefixtures("private_netns")
def test_fast_path_reads_several_sockets_in_arrival_order(twenty_per_socket: int) -> None:
    """hil.bus.fastpath over a bus whose ids span sockets: the frames in the order sent, echoes dropped."""
    from hil.bus import fastpath

    ids = list(range(0x300, 0x300 + 45))
    with _bus(45106, ids) as rx, _bus(45106, ids) as tx:
        assert len(rx.rx_sockets) >= 3
        p, own = fastpath.port(rx), fastpath.port(tx)
        assert p is not None and own is not None
        order = [ids[(k * 7) % len(ids)] for k in range(200)]
        for k, i in enumerate(order):
            own.send(i, bytes([k & 0xFF]) * 8, False, False)
        assert select.select([rx.fileno()], [], [], 1.0)[0] == [rx.fileno()]
        got = list(iter(p.recv, None))
        assert [g[0] for g in got] == order
        assert [g[1][0] for g in got] == [k & 0xFF for k in range(len(order))]
        assert own.recv() is None and own.dropped == len(order)  # its own echoes


@pytest.mark.usefixtures("private_netns")
def test_fast_path_batches_several_sockets_in_arrival_order(twenty_per_socket: int) -> None:
    """What the bus tap reads a poll with (`Port.read_all`): every socket's queue by recvmmsg
    (hil.bus.mmsg), merged in the order sent, echoes dropped, at most `most` at a time."""
    from hil.bus import fastpath

    ids = list(range(0x300, 0x300 + 45))
    with _bus(45110, ids) as rx, _bus(45110, ids) as tx:
        assert len(rx.rx_sockets) >= 3
        p, own = fastpath.port(rx), fastpath.port(tx)
        assert p is not None and own is not None and p.batches is not None
        order = [ids[(k * 7) % len(ids)] for k in range(200)]
        for k, i in enumerate(order):
            own.send(i, bytes([k & 0xFF]) * 8, False, False)
        assert select.select([rx.fileno()], [], [], 1.0)[0] == [rx.fileno()]
        time.sleep(0.01)
        first = p.read_all(150)
        got = first + p.read_all()
        assert len(first) == 150
        assert [struct.unpack_from("<I", raw)[0] for raw, _, _ in got] == order
        assert [raw[8] for raw, _, _ in got] == [k & 0xFF for k in range(len(order))]
        assert own.read_all() == [] and own.dropped == len(order)  # its own echoes


@pytest.mark.usefixtures("private_netns")
def test_bus_tap_lines_equal_python_cans_candump_writer(tmp_path: Path) -> None:
    """The tap's own candump lines (its fast path) are the ones python-can's CanutilsLogWriter writes."""
    from hil.bus.log import open_log_writer, read_log
    from hil.config import load_config
    from hil.stack.tap import BusTap

    base = load_config()
    cfg = base.with_overrides(bus={"ctrl": {**base.bus.ctrl.model_dump(), "port": 45107},
                                   "wiring": {**base.bus.wiring.model_dump(), "port": 45108}})
    tap = BusTap(cfg, tmp_path)
    tap.started = None
    frames = [can.Message(arbitration_id=0x020, data=bytes(range(4)), is_extended_id=False, is_fd=True,
                          bitrate_switch=True),
              can.Message(arbitration_id=0x701, data=b"\x01\x02", is_extended_id=False, is_fd=True,
                          bitrate_switch=False),
              can.Message(arbitration_id=0x020, data=b"\xAB" * 8, is_extended_id=False),
              can.Message(arbitration_id=0x020, data=b"", is_extended_id=False, is_remote_frame=True, dlc=0)]
    with _bus(cfg.bus.ctrl.port, [0x7FF]) as tx:
        for m in frames:
            tx.send(m)
        time.sleep(0.2)
        assert tap._drain("ctrl") == len(frames)
    tap.close()
    got = list(read_log(tmp_path / "ctrl.log"))
    ref = tmp_path / "ref.log"
    w = open_log_writer(ref, channel="ctrl")
    for m in got:
        w(m)
    w.stop()
    assert (tmp_path / "ctrl.log").read_text() == ref.read_text()
    assert [(m.arbitration_id, bytes(m.data), m.is_fd, m.bitrate_switch, m.is_remote_frame) for m in got] == [
        (m.arbitration_id, bytes(m.data), m.is_fd, m.bitrate_switch, m.is_remote_frame) for m in frames]
