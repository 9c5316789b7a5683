"""The safety reactions: the joint controllers' watchdog and safe state, the supervisor's e-stops.

All in lockstep through `hil simulate` (the stack equals it, tests/test_stack.py), on a babbling node
that takes the torques past their deadline from cycle 60 on (tests/test_can_timing.py).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from hil.arm.drive import dac_code, encoder_angle
from hil.config import load_config
from hil.sim.reference import simulate

BABBLE = '[[faults]]\nkind = "babble"\nat_cycle = 60\nevery_us = 100.0\n'


def _run(tmp_path: Path, safety: str, faults: str = BABBLE, run: str = 'trajectory = "step"'):
    p = tmp_path / "c.toml"
    p.write_text(f'base = "{Path(__file__).parents[1] / "configs" / "default.toml"}"\n[run]\n{run}\n'
                 f'[trajectory]\nstep_duration_s = 0.4\n[safety]\n{safety}\n{faults}')
    return simulate(load_config(p))


@pytest.mark.parametrize("kind", ["hold", "zero"])
def test_the_watchdog_latches_the_safe_state_and_the_supervisor_stops(tmp_path: Path, kind: str) -> None:
    tr = _run(tmp_path, f'watchdog_cycles = 4\nsafe_state = "{kind}"')
    miss, safe = tr["miss"].astype(bool), tr["safe"].astype(bool)
    ran = int(np.isfinite(tr["u"]).any(axis=1).sum())
    # Four cycles without a valid torque (60..63): the fourth miss latches the safe state; the
    # supervisor, told by EMCY, stops at the end of the next cycle.
    assert np.flatnonzero(miss.any(axis=1)).tolist() == [60, 61, 62, 63]
    assert np.flatnonzero(safe.all(axis=1)).tolist() == [63, 64] and ran == 65
    codes = tr["code"]
    if kind == "zero":
        assert np.all(codes[63:65] == 0.0)
    else:
        arm = __import__("hil").load_arm()
        q = tr["q"]  # what each controller read from its encoder
        for j in range(6):
            q_hold = q[63, j]
            for k in (63, 64):
                want = dac_code(arm.J[j] * (arm.kp[j] * (q_hold - q[k, j]) - arm.kv[j] * tr["qd_est"][k, j]),
                                arm.dac_full_scale[j], int(arm.dac_bits[j]))
                assert codes[k, j] == want, (j, k)
    s = tr.summary()
    (rec,) = s["faults"]
    assert rec["safe_state_cycle"] == {f"joint_{j}": 63 for j in range(1, 7)} and rec["stopped_at_cycle"] == 64
    assert [e["text"] for e in s["events"] if e["kind"] == "run"][-1] == "stop: joint_1 safe state"


def test_before_the_watchdog_the_miss_policy_holds(tmp_path: Path) -> None:
    tr = _run(tmp_path, "watchdog_cycles = 100000")
    assert not tr["safe"].any() and tr["miss"][60:].all()  # the run goes on, every torque late
    assert np.all(tr["code"][60:] == tr["code"][59])  # 'hold': the last code good before the fault


def test_a_following_error_past_its_limit_stops_the_run(tmp_path: Path) -> None:
    # Joint 2 follows T1 to about 0.016 rad; a limit of 0.005 rad is passed early in the first move.
    tr = _run(tmp_path, "following_error_rad = [0.5, 0.005, 0.5, 0.5, 0.5, 0.5]", faults="",
              run='trajectory = "T1"')
    q_d = tr["q_d"][:, 1]
    q = np.array([encoder_angle(c, 65536) for c in tr["enc"][:, 1]])
    first = int(np.flatnonzero(np.abs(q_d - q) > 0.005)[0])  # the test's own look at the reported counts
    ran = int(np.isfinite(tr["u"]).any(axis=1).sum())
    assert ran == first + 1  # the supervisor stopped in that very cycle: nothing after it was released
    events = [e["text"] for e in tr.summary()["events"] if e["kind"] == "fault"]
    assert len(events) == 1 and events[0].startswith("joint_2: following error") and f"cycle {first}" in events[0]
