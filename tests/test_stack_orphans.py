"""`hil run` SIGKILLed itself (the launcher, not its group): no child outlives it.

The launcher cannot take anything down when it is SIGKILLed; each child asked the kernel to be sent
SIGTERM when its parent dies (PR_SET_PDEATHSIG, hil/stack/launcher.py), so each node still writes its
record and the bus tap closes its logs.
"""

from __future__ import annotations

import signal
import subprocess
import time
from pathlib import Path

import pytest
from conftest import kill_group, out_of_reach, run_diagnostics, wait_for_syncs
from test_stack import NODES, STEP, decoded, of, shell_processes

from hil.bus.log import read_log
from hil.stack.launcher import POLLER

pytestmark = pytest.mark.stack


@pytest.mark.parametrize("mode", ["lockstep", "realtime"])
def test_a_sigkilled_launcher_leaves_no_orphan(stack_runner, tmp_path: Path, mode: str) -> None:
    out = tmp_path / mode
    # Realtime with idle pollers (whatever the machine's cpuidle driver): they too must not outlive it.
    # No detection may end the run before the launcher is killed (conftest.out_of_reach).
    config = stack_runner.config({**STEP, "trajectory.step_duration_s": 30.0, "timing.idle_pollers": True,
                                  **out_of_reach()}, out)
    with open(tmp_path / f"{mode}.stdout.txt", "w") as log:
        proc = stack_runner.popen(stack_runner.args(config, out, mode=mode), stdout=log, stderr=subprocess.STDOUT)
        try:
            wait_for_syncs(proc, out, 20, time.monotonic() + 120)  # until the run is under way
            # Every row by its title: a moment's retry, where a loaded machine shows a child half-way through
            # setting its title, or the idle pollers (started at START) not yet up.
            want, until = {*NODES, "bus_tap", *([POLLER] * (mode == "realtime"))}, time.monotonic() + 5.0
            while True:
                children = shell_processes(out)
                if {args[1] for args in children.values()} == want or time.monotonic() > until:
                    break
                time.sleep(0.1)
            assert {args[1] for args in children.values()} == want, children
            proc.send_signal(signal.SIGKILL)  # the launcher alone
            assert proc.wait(10) == -signal.SIGKILL
            t_give_up = time.monotonic() + 60
            while (left := shell_processes(out)) and time.monotonic() < t_give_up:
                time.sleep(0.1)
            assert not left, f"orphaned node processes after the launcher's SIGKILL: {left}"
        finally:
            kill_group(proc)  # the children are in the launcher's process group: whatever is left goes
            proc.wait()
    # Each child was sent SIGTERM and stopped as it does on Ctrl-C: the nodes wrote their records
    # (summary.json is the launcher's, so there is none), the tap its logs up to the end.
    assert not (out / "summary.json").exists()
    for role in NODES:
        assert (out / "nodes" / f"{role}.json").is_file(), f"{role}: no record\n{run_diagnostics(out)}"
        assert (out / "nodes" / f"{role}.npz").is_file(), role
    syncs = [sig["cycle"] for _, sig in of(decoded(out)["ctrl"], "SYNC")]
    assert len(syncs) >= 20 and syncs == list(range(len(syncs)))
    assert list(read_log(out / "wiring.log"))
