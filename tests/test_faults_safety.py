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


@pytest.mark.parametrize("mode", ["lockstep", "realtime"])
def test_a_following_error_stops_lockstep_at_the_end_of_its_cycle_and_realtime_at_once(mode: str) -> None:
    # Lockstep: the STOP waits until the cycle's traffic is in, so the joint controllers have the cycle's
    # torques before it, whichever of the coprocessor and the supervisor sends first (a stack under load
    # once stopped a cycle's DAC codes short of the reference's). Realtime: at once.
    from test_mutation_holes import config, feed, names, node, ready

    from hil.arm.drive import encoder_count
    from hil.supervisor.node import STOP_FOLLOWING

    sup = node("supervisor", config(mode=mode, safety={"following_error_rad": [0.01] * 6}))
    ready(sup, 0.0)
    sup.idle(1.0)
    if mode == "realtime":
        sup.on_cycle_timer(sup.t0)  # SYNC(0)
    assert sup.state == "RUN" and sup.cycle == 0

    def state(j: int, off: float) -> list:
        count = encoder_count(sup._q[0][j - 1] + off, sup.cpr[j - 1])
        return feed(sup, f"JOINT_STATE_J{j}", 1.01, cycle=0, enc_count=count, qd_est=0.0, u=0.0, crc=0)

    out = state(2, 0.5)  # half a radian off: past its 0.01 rad
    faults = [e["text"] for e in sup.events if e["kind"] == "fault"]
    assert len(faults) == 1 and faults[0].startswith("joint_2: following error")
    if mode == "realtime":
        assert names(out) == ["RUN_CONTROL"] and sup.finished and sup.stopped[0] == STOP_FOLLOWING
        return
    assert out == [] and not sup.finished  # the cycle's other states and its torques still to come
    assert state(3, 0.5) == []  # a second joint past its limit in the same cycle: the same stop
    for j in (1, 4, 5, 6):
        assert state(j, 0.0) == []
    assert len([e for e in sup.events if e["kind"] == "fault"]) == 1
    torque = dict.fromkeys(sup.codec.frame("TORQUE_CMD")._fields, 0)
    out = feed(sup, "TORQUE_CMD", 1.012, **torque)  # the cycle is complete: now the STOP, in cycle 0
    assert names(out) == ["RUN_CONTROL"] and sup.finished and sup.cycle == 0 and sup.stopped[0] == STOP_FOLLOWING
    assert [e["text"] for e in sup.events if e["kind"] == "run"][-1] == "stop: joint_2 following error"
