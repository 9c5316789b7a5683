"""The realtime stack delivers its torques on time: an assertion that can fail.

tests/test_stack.py's realtime test only checks that the figures are reported; on this 2-core VM the
stack misses most 1 ms deadlines at the 2 ms period (README, "Figures"). Here the period and the deadline
are generous enough for the machine (20 ms and 15 ms) and the test asserts zero misses, so a stack that
loses or delays torques in realtime mode fails it. The nodes run at SCHED_FIFO when the tests run as root.
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest
from conftest import run_diagnostics as _diag

from hil.stack.sched import DMA_LATENCY

pytestmark = pytest.mark.stack




def test_realtime_torques_are_on_time_at_a_generous_period(stack_runner, tmp_path: Path) -> None:
    # Issue 7 (realtime) will tighten this to the paper's figures: a 2 ms period and a 1 ms deadline.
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
    }
    rc, s = stack_runner(over, out, mode="realtime")
    assert rc == 0, _diag(out)
    n = 51
    assert s["mode"] == "realtime" and s["cycles"] == n and s["period_s"] == 0.02 and s["complete"] is True
    d = s["deadline"]
    assert d["applies"] is True and d["deadline_us"] == 15000.0
    assert d["cycles_run"] == n and d["cycles"] == n  # every cycle ran and got its torque command
    late = {nd["name"]: nd["misses"] for nd in s["nodes"] if nd["misses"]}
    assert d["misses"] == 0 and d["joint_misses"] == [0] * 6 and not late, (d, late, _diag(out))
    assert d["torque_latency_us"]["max"] < d["deadline_us"]
    # The idle CPUs polled for the run where it is permitted (root), and the summary says which.
    ip = s["idle_poll"]
    assert ip["requested"] is True and ip["held"] == (os.geteuid() == 0 and os.path.exists(DMA_LATENCY)), ip
