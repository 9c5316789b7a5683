"""The shell's frame path in one process: a joint controller's (and the coprocessor's) Shell on real
udp_loopback buses, driven frame by frame from a second bus, as the stack drives it.

What is pinned here: which reader each socket gets (the fused reader of a wake-up socket, `read_box` for
a mailbox whose timestamps the node does not use), that a wake-up frame is still judged on its kernel
receive time, that off-common-case frames (a bad CRC) still reach the general path, and that the
emitters send exactly the DBC's bytes and refuse a value off its range as the general path does.
"""

from __future__ import annotations

import select
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from conftest import StackRunner

from hil.bus import fastpath
from hil.bus.open import open_bus
from hil.bus.udp_loopback import ACCEPT_NONE, accept_ids
from hil.config import load_config
from hil.stack.shell import Shell


@pytest.fixture
def rig(stack_runner: StackRunner, tmp_path: Path) -> Iterator[tuple[Shell, dict, object]]:
    """A realtime joint_1 shell, open, in RUN; a driver port per bus; a listener on the joint's outputs."""
    cfg_path = stack_runner.config({"run.mode": "realtime"}, tmp_path / "run")
    cfg = load_config(cfg_path)
    sh = Shell("joint_1", cfg, None)
    sh.open()
    codec = sh.codec
    buses = {b: open_bus(getattr(cfg.bus, b), f"{b}-driver", ACCEPT_NONE) for b in ("ctrl", "wiring")}
    drv = {b: fastpath.port(bus) for b, bus in buses.items()}
    out_ids = [codec.frame_id(n) for n in ("JOINT_STATE_J1", "DAC_J1")]
    listen = {b: open_bus(getattr(cfg.bus, b), f"{b}-listen", accept_ids(out_ids)) for b in ("ctrl", "wiring")}
    sh.node.state = "RUN"
    sh.in_run = True
    try:
        yield sh, drv, listen
    finally:
        sh.close()
        for bus in [*buses.values(), *listen.values()]:
            bus.shutdown()


def _tx(sh: Shell, drv: dict, name: str, raw: bytes | None = None, **kw: object) -> None:
    codec = sh.codec
    cls = codec.frame(name)
    if "crc" in cls._fields:
        kw["crc"] = 0
    info = codec.info(name)
    data = raw if raw is not None else codec.pack(cls(**kw))
    drv[info.bus].send(info.frame_id, data, info.is_fd, info.bitrate_switch)


def _received(listen: dict, sh: Shell, name: str) -> list[bytes]:
    port = fastpath.port(listen[sh.codec.info(name).bus])
    got = []
    deadline = time.monotonic() + 1.0
    while not got and time.monotonic() < deadline:
        got = [data for can_id, data, _ in port.recv_all() if can_id == sh.codec.frame_id(name)]
    return got


def _serve(sh: Shell, fd: int) -> int:
    """As the loop does: the socket's reader while select says it is readable; how many times."""
    n = 0
    while select.select([fd], (), (), 0)[0]:
        sh.fused[fd]()
        n += 1
    return n


def _wake_fd(sh: Shell, name: str) -> int:
    i = sh.codec.frame_id(name)
    return next(fd for fd, (_, routes) in sh.wake.items() if i in routes)


def test_readers_by_socket(rig: tuple) -> None:
    sh, _, _ = rig
    # Every wake-up socket has its fused reader; both mailboxes (setpoint, count) are read without timestamps.
    assert set(sh.fused) == set(sh.wake)
    assert sh.fused_boxes is not None and [d.__name__ for d in sh.fused_boxes] == ["read_box", "read_box"]


@pytest.mark.parametrize("slots", [fastpath.BATCH_SLOTS, 4])
def test_coprocessor_sync_mailbox_and_its_burst(stack_runner: StackRunner, tmp_path: Path, slots: int,
                                                monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(fastpath, "BATCH_SLOTS", slots)  # 4: the burst takes two recvmmsg
    cfg = load_config(stack_runner.config({"run.mode": "realtime"}, tmp_path / "run"))
    sh = Shell("dynamics", cfg, None)
    sh.open()
    bus = open_bus(cfg.bus.ctrl, "ctrl-driver", ACCEPT_NONE)
    drv = {"ctrl": fastpath.port(bus)}
    try:
        # Its lateness runs from SYNC's arrival (NodeBase.stamped): the stamped reader, not read_box.
        assert sh.fused_boxes is not None and [d.__name__ for d in sh.fused_boxes] == ["drain"]
        sh.node.state = "RUN"
        sh.in_run = True
        _tx(sh, drv, "SYNC", cycle=0)
        for j in range(1, 7):
            _tx(sh, drv, f"JOINT_STATE_J{j}", cycle=0, enc_count=0, qd_est=0.0, u=0.0)
        time.sleep(0.01)
        # The six joint states are a burst (NodeBase.bursts): one call of the reader takes them all, by
        # recvmmsg (hil.bus.mmsg), in as many system calls as its slots need.
        (fd,) = sh.fused
        assert sh.fused[fd].__qualname__.startswith("Shell._fused_batch")
        assert sh.ports["ctrl"].batches[0].slots == slots
        sh.fused[fd]()
        assert sh.ports["ctrl"].received == 6 and not select.select([fd], (), (), 0)[0]
        assert sh.node.computed == 0  # and it computed the torques of cycle 0
    finally:
        sh.close()
        bus.shutdown()


def test_a_cycle_through_the_fused_path(rig: tuple) -> None:
    sh, drv, listen = rig
    node, codec = sh.node, sh.codec
    _tx(sh, drv, "SETPOINT_J1", cycle=0, q_d=0.0, qd_d=0.0, qdd_d=0.0)
    _tx(sh, drv, "ENCODER_J1", cycle=0, count=100)
    time.sleep(0.01)
    sent = time.monotonic()
    _tx(sh, drv, "SYNC", cycle=0)
    time.sleep(0.02)  # read 20 ms after it arrived
    sh.fused[_wake_fd(sh, "SYNC")]()
    # Judged on the kernel's receive time, not on when the shell looked.
    assert sent <= node.sync_time < sent + 0.01
    assert node.handled_at >= sent + 0.02
    states = _received(listen, sh, "JOINT_STATE_J1")
    assert len(states) == 1 and codec.unpack(codec.frame_id("JOINT_STATE_J1"), states[0]).enc_count == 100
    # The emitter sent exactly the DBC's bytes for the frame the node built.
    st = codec.unpack(codec.frame_id("JOINT_STATE_J1"), states[0])
    assert codec.pack(st) == states[0]
    tq = {f: 0 for f in codec.frame("TORQUE_CMD")._fields}
    tq.update(cycle=0, tau_code_1=1234)
    _tx(sh, drv, "TORQUE_CMD", **tq)
    time.sleep(0.002)
    sh.fused[_wake_fd(sh, "TORQUE_CMD")]()
    dacs = _received(listen, sh, "DAC_J1")
    # The torque arrived more than the 1 ms deadline after SYNC arrived (the shell looked 20 ms late):
    # a miss, and the policy's code went out instead (hold: the last code, 0).
    assert len(dacs) == 1 and node.timing.misses == 1 and node.timing.policy["hold"] == 1
    assert sh.ports["ctrl"].received == 2 and sh.ports["ctrl-mailbox"].received == 1


def test_a_bad_crc_reaches_the_general_path(rig: tuple) -> None:
    sh, drv, _ = rig
    codec = sh.codec
    good = codec.pack(codec.frame("SYNC")(cycle=0))
    tq = {f: 0 for f in codec.frame("TORQUE_CMD")._fields}
    tq.update(cycle=0)
    raw = bytearray(codec.pack(codec.frame("TORQUE_CMD")(**tq)))
    raw[2] ^= 0xFF  # the payload changed, its E2E checksum not
    _tx(sh, drv, "SYNC", raw=good)
    _tx(sh, drv, "TORQUE_CMD", raw=bytes(raw))
    time.sleep(0.002)
    # One frame a wake-up on this socket (the controller's frames are no burst): select reports the second.
    assert _serve(sh, _wake_fd(sh, "SYNC")) == 2
    assert sh.bad_frames == 1 and sh.node.timing.bad_frames == 1


def test_an_emitter_refuses_a_value_off_its_range(rig: tuple, capsys: pytest.CaptureFixture) -> None:
    sh, _, listen = rig
    cls = sh.codec.frame("DAC_J1")
    sh.send([cls(cycle=0, code=10**9)])  # far outside the DAC's 16 bits
    sh.send([cls(cycle=1, code=10**9)])
    assert sh.unsendable == 2 and cls in sh.emit
    assert "not sent" in capsys.readouterr().err
    assert _received(listen, sh, "DAC_J1") == []


def test_the_general_path_judges_on_the_kernel_time_stamp(rig: tuple) -> None:
    # The general path (node faults, SocketCAN, several sockets) dates a frame as the fused reader does:
    # by its receive time stamp, and a wake-up's frame goes into the wake-lateness record.
    sh, _, _ = rig
    codec, node = sh.codec, sh.node
    fd = _wake_fd(sh, "SYNC")
    now = time.monotonic()
    stamp = now - 0.02 + sh.wall_offset  # arrived 20 ms ago, on the wall clock as the kernel gives it
    sh._deliver((codec.frame_id("SYNC"), codec.pack(codec.frame("SYNC")(cycle=0)), stamp), sh.wake[fd][1], now)
    assert node.sync_time == pytest.approx(now - 0.02, abs=1e-6) and node.handled_at == now
    assert sh.n_wakes == 1 and sh.wakes_us[0] == pytest.approx(20_000.0, abs=1.0)
