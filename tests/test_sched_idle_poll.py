"""`timing.idle_poll`: the launcher's PM QoS request (/dev/cpu_dma_latency = 0) for a run; and
`timing.idle_pollers`, the SCHED_IDLE spinners that stand in for it where the kernel has no cpuidle driver."""

from __future__ import annotations

import struct
from pathlib import Path

from hil.config import load_config
from hil.stack.sched import IdlePoll, cpuidle_driver, idle_poller_cpus

RT = {"run": {"mode": "realtime"}}


def _driver(tmp_path: Path, name: str | None) -> str:
    p = tmp_path / "current_driver"
    if name is not None:
        p.write_text(name + "\n")
    return str(p)


def test_lockstep_asks_too(tmp_path: Path) -> None:
    target = tmp_path / "qos"
    target.write_bytes(b"")
    ip = IdlePoll(load_config(), str(target), _driver(tmp_path, "none"))  # lockstep: a chain of wake-ups
    assert ip.record == {"requested": True, "held": True, "why": None, "cpuidle_driver": "none",
                         "pollers": {"cpus": [], "why": "lockstep", "cpu_s": None}} and ip.fd is not None
    assert target.read_bytes() == struct.pack("i", 0)
    ip.close()


def test_realtime_writes_zero_and_holds_it_until_closed(tmp_path: Path) -> None:
    target = tmp_path / "qos"
    target.write_bytes(b"")
    ip = IdlePoll(load_config().with_overrides(**RT), str(target), _driver(tmp_path, "haltpoll"))
    assert ip.record == {"requested": True, "held": True, "why": None, "cpuidle_driver": "haltpoll", "pollers": {
        "cpus": [], "why": "cpuidle driver haltpoll: the PM QoS request keeps idle CPUs polling", "cpu_s": None}}
    assert ip.fd is not None
    assert target.read_bytes() == struct.pack("i", 0)
    ip.close()
    assert ip.fd is None
    ip.close()  # twice is harmless


def test_refused_or_switched_off_says_why(tmp_path: Path) -> None:
    rt = load_config().with_overrides(run={"mode": "realtime"})
    missing = tmp_path / "no" / "qos"
    ip = IdlePoll(rt, str(missing))
    assert ip.record["requested"] is True and ip.record["held"] is False and str(missing) in ip.record["why"]
    off = IdlePoll(rt.with_overrides(timing={"idle_poll": False}), str(missing), _driver(tmp_path, None))
    assert off.record == {"requested": False, "held": False, "why": "timing.idle_poll = false",
                          "cpuidle_driver": None, "pollers": {"cpus": [], "why": "timing.idle_poll = false",
                                                              "cpu_s": None}}


def test_the_cpuidle_driver_is_read_or_none(tmp_path: Path) -> None:
    assert cpuidle_driver(_driver(tmp_path, "haltpoll")) == "haltpoll"
    assert cpuidle_driver(str(tmp_path / "missing")) is None


def test_idle_pollers_stand_in_where_pm_qos_cannot(tmp_path: Path) -> None:
    rt, cpus = load_config().with_overrides(**RT), {1, 0}
    # No cpuidle driver (or none at all): realtime gets a poller on every CPU it may run on.
    assert idle_poller_cpus(rt, "none", cpus) == ([0, 1], None)
    assert idle_poller_cpus(rt, None, cpus) == ([0, 1], None)
    # A driver that honours PM QoS: none under "auto", on every CPU under true.
    assert idle_poller_cpus(rt, "acpi_idle", cpus)[0] == []
    forced = rt.with_overrides(timing={"idle_pollers": True})
    assert idle_poller_cpus(forced, "acpi_idle", cpus) == ([0, 1], None)
    assert idle_poller_cpus(forced.with_overrides(timing={"idle_poll": False}), "none", cpus) == ([0, 1], None)
    # Never in lockstep, never when switched off, and not under "auto" with idle_poll off.
    assert idle_poller_cpus(load_config().with_overrides(timing={"idle_pollers": True}), "none", cpus) == (
        [], "lockstep")
    assert idle_poller_cpus(rt.with_overrides(timing={"idle_pollers": False}), "none", cpus) == (
        [], "timing.idle_pollers = false")
    assert idle_poller_cpus(rt.with_overrides(timing={"idle_poll": False}), "none", cpus) == (
        [], "timing.idle_poll = false")
    ip = IdlePoll(rt, str(tmp_path / "no-qos"), _driver(tmp_path, "none"))
    assert ip.poller_cpus and ip.record["pollers"]["cpus"] == ip.poller_cpus
    ip.pollers_cpu_s = 1.5
    ip.close()
    assert ip.record["pollers"]["cpu_s"] == 1.5
