"""tools/probe_cycle.py, the raw-socket floor of the stack's cycle: every frame of every cycle goes round."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.usefixtures("private_netns")
def test_the_probe_runs_the_whole_cycle(tmp_path: Path) -> None:
    out = tmp_path / "probe.json"
    # Lockstep and SCHED_OTHER: no FIFO process that could stall a realtime stack beside it.
    subprocess.run([sys.executable, str(ROOT / "tools" / "probe_cycle.py"), "--lockstep", "--tap", "--no-fifo",
                    "--cycles", "100", "--json", str(out)], check=True, timeout=120, capture_output=True)
    fig = json.loads(out.read_text())
    assert fig["torques_seen"] == 100  # every cycle's TORQUE_CMD reached joint 1 after its SYNC
    assert fig["tap_frames"] == 100 * 26  # SYNC, 6 setpoints, 6 states, 1 torque, 6 DAC, 6 encoder counts
    assert set(fig["cpu_per_cycle_us"]) == {"supervisor", "bus_tap", "plant", "dynamics",
                                            *(f"joint_{j}" for j in range(1, 7))}
    assert 0 < fig["nodes_cpu_fraction"] < fig["with_tap_cpu_fraction"]


def test_the_probe_refuses_a_bad_cycle_count() -> None:
    r = subprocess.run([sys.executable, str(ROOT / "tools" / "probe_cycle.py"), "--cycles", "0"],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "--cycles 0" in r.stderr
