"""`timing.idle_poll`: the launcher's PM QoS request (/dev/cpu_dma_latency = 0) for a run."""

from __future__ import annotations

import struct
from pathlib import Path

from hil.config import load_config
from hil.stack.sched import IdlePoll


def test_lockstep_asks_too(tmp_path: Path) -> None:
    target = tmp_path / "qos"
    target.write_bytes(b"")
    ip = IdlePoll(load_config(), str(target))  # lockstep: a cycle is a chain of wake-ups
    assert ip.record == {"requested": True, "held": True, "why": None} and ip.fd is not None
    assert target.read_bytes() == struct.pack("i", 0)
    ip.close()


def test_realtime_writes_zero_and_holds_it_until_closed(tmp_path: Path) -> None:
    target = tmp_path / "qos"
    target.write_bytes(b"")
    ip = IdlePoll(load_config().with_overrides(run={"mode": "realtime"}), str(target))
    assert ip.record == {"requested": True, "held": True, "why": None} and ip.fd is not None
    assert target.read_bytes() == struct.pack("i", 0)
    ip.close()
    assert ip.fd is None
    ip.close()  # twice is harmless


def test_refused_or_switched_off_says_why(tmp_path: Path) -> None:
    rt = load_config().with_overrides(run={"mode": "realtime"})
    missing = tmp_path / "no" / "qos"
    ip = IdlePoll(rt, str(missing))
    assert ip.record["requested"] is True and ip.record["held"] is False and str(missing) in ip.record["why"]
    off = IdlePoll(rt.with_overrides(timing={"idle_poll": False}), str(missing))
    assert off.record == {"requested": False, "held": False, "why": "timing.idle_poll = false"}
