"""The stack on real SocketCAN: `hil run` inside a small VM whose kernel has CAN (scripts/vcan-vm).

This machine's kernel has no AF_CAN, so every other stack test runs on udp_loopback. Here the VM brings
up vcan0 and vcan1 (mtu 72, CAN FD), and a short lockstep run with `interface = "auto"` on both buses
(configs/vcan_vm.toml: the default run on the step trajectory) runs there. Then, on the host:

1. `auto` picked socketcan in every node. The stack logs its choice (hil.bus.open.resolve_interface) at
   INFO but configures no logging, and summary.json does not say; so the VM's Python processes get
   tests/vcan_vm_site/sitecustomize.py, which appends those lines with each process's pid to a file,
   and the pids are matched with summary.json's nodes.
2. DIR/traces.npz equals `hil simulate`'s on the same config (the run's DIR/config.json, run here on
   the host with the bus tables left at their defaults: the simulation opens no bus), bit for bit,
   array by array.
3. The candump logs DIR/ctrl.log and DIR/wiring.log name vcan0 and vcan1 on every frame, and hold the
   whole run.

Where the VM cannot boot (not root, no qemu, no kernel image, ...), the test skips saying why; under CI
that is a failure (conftest.skip_or_fail). Under emulation a lockstep cycle takes about 0.1 s and
`hil run` takes minutes to import and start nine processes, so the start timeout is raised
(configs/vcan_vm.toml) and the run folder is staged in the guest's memory (scripts/vcan-vm
--stage). 6-6.5 minutes in all on the project's shared 2-vCPU machine under load (load average 5-12),
with the kernels compiled on the host (scripts/vcan-vm does that); most of it is Python importing hil
under emulation.
"""

from __future__ import annotations

import json
import re
import subprocess
import sys
import time
from pathlib import Path

import cantools
import numpy as np
import pytest
import vcan_vm
from conftest import skip_or_fail

from hil.bus.log import read_log
from hil.config import dump_config, load_config, parse_config

pytestmark = [pytest.mark.stack, pytest.mark.vm]

ROOT = Path(__file__).resolve().parents[1]
HIL = ROOT / ".venv" / "bin" / "hil"
VM_CONFIG = ROOT / "configs" / "vcan_vm.toml"
DBC = ROOT / "configs" / "hil.dbc"
VM_TIMEOUT_S = 1200.0  # a cold numba cache in the guest alone takes about 5 minutes
CHANNELS = {"ctrl": "vcan0", "wiring": "vcan1"}
RERUN_OFF = ["--rerun", "off"]  # the test is about the buses, not a recording
CHOICE = re.compile(r"^(\d+) bus (\S+): (socketcan|udp_multicast) ?(\S*)")


def _hil() -> list[str]:
    return [str(HIL)] if HIL.exists() else [sys.executable, "-m", "hil.cli"]


def _host_config(run_config: Path, path: Path) -> Path:
    """The run's effective config with the bus tables at their defaults, for `hil simulate` on the host."""
    raw = json.loads(run_config.read_text())
    raw.pop("bus")
    dump_config(parse_config(raw), path)
    return path


def _tail(path: Path, n: int = 4000) -> str:
    return path.read_text(errors="replace")[-n:] if path.exists() else f"({path.name} missing)"


def test_stack_on_socketcan_in_a_vm(private_netns, tmp_path: Path) -> None:
    why = vcan_vm.unavailable()
    if why:
        skip_or_fail(why)
    cfg = load_config(VM_CONFIG)
    assert cfg.bus.ctrl.interface == cfg.bus.wiring.interface == "auto"
    assert (cfg.bus.ctrl.channel, cfg.bus.wiring.channel) == (CHANNELS["ctrl"], CHANNELS["wiring"])
    out = tmp_path / "run"  # staged: a tmpfs in the guest, copied here at the end
    choices = tmp_path / "bus-choice.log"
    vm_log = tmp_path / "vm.stdout.txt"

    t0 = time.monotonic()
    try:
        done = vcan_vm.run([*_hil(), "run", str(VM_CONFIG), "--out", str(out), *RERUN_OFF],
                           rwdirs=[tmp_path], stages=[out], timeout_s=VM_TIMEOUT_S, log=vm_log,
                           env={"PYTHONPATH": str(vcan_vm.SITE), "HIL_BUS_CHOICE_LOG": str(choices)})
    except TimeoutError as exc:
        pytest.fail(str(exc))
    wall = time.monotonic() - t0
    print(f"\nvcan VM: scripts/vcan-vm took {wall:.1f} s (boot, start-up and run)")
    diag = f"scripts/vcan-vm exited {done.returncode} after {wall:.0f} s\n{done.stdout[-4000:]}\n" + "\n".join(
        f"--- logs/{f.name}\n{_tail(f, 2000)}" for f in sorted((out / "logs").glob("*.log")) if f.stat().st_size)
    assert done.returncode == 0, diag
    s = json.loads((out / "summary.json").read_text())
    assert s["exit"]["status"] == 0, diag
    assert set(s["exit"]["node_exit_codes"].values()) == {0}, (s["exit"], diag)
    assert s["complete"] is True, ({k: s.get(k) for k in ("missing", "bus_tap")}, diag)
    n = s["cycles"]
    assert s["mode"] == "lockstep" and s["trajectory"] == "step" and n == 101
    print(f"vcan VM: hil run there: wall {s['wall_s']:.1f} s, of which start-up {s.get('startup_s')} s")

    # 1. `auto` picked socketcan, in every node and on each bus's own device.
    lines = choices.read_text().splitlines() if choices.exists() else []
    picked: dict[int, list[tuple[str, str, str]]] = {}
    for line in lines:
        m = CHOICE.match(line)
        assert m, f"unexpected line in the bus-choice log: {line!r}"
        pid, bus, kind, channel = m.groups()
        picked.setdefault(int(pid), []).append((bus, kind, channel))
    assert lines, f"no process logged its bus choice ({choices})\n{diag}"
    for pid, opened in picked.items():
        for bus, kind, channel in opened:
            assert kind == "socketcan" and channel == CHANNELS[bus.split("-")[0]], (pid, bus, kind, channel)
    nodes = {nd["name"]: nd["pid"] for nd in s["nodes"]}
    assert len(nodes) == 9
    tap = s.get("bus_tap") or {}
    if tap.get("pid") is not None:  # the tap, which writes the candump logs, is a process of its own
        nodes["bus_tap"] = tap["pid"]
    missing = {name: pid for name, pid in nodes.items() if pid not in picked}
    assert not missing, f"processes that logged no bus choice: {missing}; logged: {sorted(picked)}"

    # 2. The traces equal the reference simulation's, run on the host.
    sim = tmp_path / "sim"
    host_cfg = _host_config(out / "config.json", tmp_path / "host.json")
    ref_done = subprocess.run([*_hil(), "simulate", str(host_cfg), "--out", str(sim), *RERUN_OFF],
                              capture_output=True, text=True, timeout=600, cwd=str(ROOT))
    assert ref_done.returncode == 0, ref_done.stdout + ref_done.stderr
    with np.load(out / "traces.npz") as a, np.load(sim / "traces.npz") as b:
        got, ref = dict(a), dict(b)
    common = sorted(set(got) & set(ref))
    assert {"q_true", "qd_true", "enc", "code", "u", "qd_est", "tau_ct", "t_done_us", "miss"} <= set(common)
    for key in common:
        assert got[key].shape == ref[key].shape, key
        if not np.array_equal(got[key], ref[key], equal_nan=True):
            where = np.argwhere(~((got[key] == ref[key]) | (np.isnan(got[key]) & np.isnan(ref[key]))))
            pytest.fail(f"{key}: the stack on SocketCAN differs from hil simulate, first at {where[:5].tolist()}")
    print(f"vcan VM: {len(common)} trace arrays equal hil simulate's")

    # 3. The candump logs name the SocketCAN devices, and hold the whole run.
    db = cantools.database.load_file(str(DBC))
    per_cycle = {"ctrl": db.get_message_by_name("SYNC"), "wiring": db.get_message_by_name("DAC_J1")}
    for bus, channel in CHANNELS.items():
        msgs = list(read_log(out / f"{bus}.log"))
        assert msgs, f"{bus}.log is empty"
        named = {m.channel for m in msgs}
        assert named == {channel}, f"{bus}.log names {named}, not {channel}"
        frame = per_cycle[bus]
        cycles = [db.decode_message(m.arbitration_id, bytes(m.data))["cycle"]
                  for m in msgs if m.arbitration_id == frame.frame_id]
        assert cycles == list(range(n)), f"{bus}.log: {frame.name} of {len(cycles)} cycles, not {n}"
