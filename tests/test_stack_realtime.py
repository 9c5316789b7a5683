"""The realtime stack loses no frame and accounts for every deadline, at a generous period.

A deadline kept or missed is the host's to decide as much as the code's: on this shared 2-core VM a host
stall of 30-110 ms now and then outlasts any deadline (measured-here.md), so "zero misses" would fail some
day whatever the code. The miss rate is a figure of `hil bench loop` (`realtime_miss_rate`, against its
target there). What no host stall can break is asserted here: every cycle runs, every joint state and every
torque command reaches the bus once, in order, and each miss the summary counts is one the joint
controllers saw and answered with their miss policy. The nodes run at SCHED_FIFO when the tests run as root.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest
from conftest import out_of_reach
from conftest import run_diagnostics as _diag
from test_stack import JOINTS, decoded, of

from hil.stack.sched import DMA_LATENCY

pytestmark = pytest.mark.stack


def test_realtime_loses_no_frame_and_accounts_for_every_miss(stack_runner, tmp_path: Path) -> None:
    out = tmp_path / "rt20"
    over = {
        "run.trajectory": "step", "trajectory.step_duration_s": 1.0,
        "run.period_s": 0.02, "timing.deadline_us": 15000.0,
        # RK4 over a 20 ms period: the 0.3 ms amplifier lag needs h <= 0.83 ms, so at least 24 substeps.
        "plant.substeps": 32,
        # The nodes at SCHED_FIFO (as root), as a realtime controller would run: the VM is shared, and at
        # SCHED_OTHER other processes' load alone made 3 of 10 runs here miss a 15 ms deadline (with FIFO,
        # 1 of 10, under a load average of 7-11 on the 2 vCPUs, from a system-wide stall of 30-60 ms).
        "timing.sched_fifo": True,
        # No detection may end the run: a host stall outlasting the watchdog is the host's, not the code's.
        **out_of_reach(),
    }
    rc, s = stack_runner(over, out, mode="realtime")
    assert rc == 0, _diag(out)
    n = 51
    assert s["mode"] == "realtime" and s["cycles"] == n and s["period_s"] == 0.02 and s["complete"] is True
    d = s["deadline"]
    assert d["applies"] is True and d["deadline_us"] == 15000.0
    assert d["cycles_run"] == n and d["cycles"] == n  # every cycle ran and got its torque command
    # Every torque was computed and every frame of the cycle reached the bus once, in cycle order.
    ctrl = decoded(out)["ctrl"]
    assert [sig["cycle"] for _, sig in of(ctrl, "TORQUE_CMD")] == list(range(n))
    for j in JOINTS:
        assert [sig["cycle"] for _, sig in of(ctrl, f"JOINT_STATE_J{j[6:]}")] == list(range(n)), j
    # Each miss the summary counts is one a joint controller saw, and answered with its policy.
    miss = np.load(out / "traces.npz")["miss"].astype(bool)
    assert d["joint_misses"] == miss.sum(axis=0).tolist() and d["misses"] == int(miss.any(axis=1).sum())
    nodes = {nd["name"]: nd for nd in s["nodes"]}
    for j in JOINTS:
        assert nodes[j]["misses"] == d["joint_misses"][int(j[6:]) - 1], (j, nodes[j])
        assert sum(nodes[j]["miss_policy"].values()) == nodes[j]["misses"], (j, nodes[j])
    assert np.isfinite(np.load(out / "traces.npz")["t_done_us"]).all()  # each cycle's completion time, measured
    # The idle CPUs polled for the run where it is permitted (root), and the summary says which.
    ip = s["idle_poll"]
    assert ip["requested"] is True and ip["held"] == (os.geteuid() == 0 and os.path.exists(DMA_LATENCY)), ip
