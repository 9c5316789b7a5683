"""Node and bus-off faults in the stack, lockstep and seeded: one test per kind (docs/faults.md).

Each runs `hil run` on a 0.3 s step (151 cycles) with the fault at cycle 40 and asserts: the fault
happened (on the bus and in the traces), it was detected with its latency in cycles, the reaction, and
nothing recorded was lost (the traces equal `hil simulate`'s under the same fault bit for bit, the
summary is complete up to the stop, the bus logs read back with the DBC).
"""

from __future__ import annotations

import signal
from pathlib import Path

import numpy as np
import pytest
from conftest import out_of_reach
from conftest import run_diagnostics as _diag
from test_stack import assert_equals_reference, assert_no_orphans, decoded, of

from hil.config import load_config
from hil.faults.nodes import node_plan

pytestmark = pytest.mark.stack

N = 151
BASE = {"run.trajectory": "step", "trajectory.step_duration_s": 0.3, "timing.heartbeat_timeout_s": 0.1}


def _run(stack_runner, tmp_path: Path, name: str, fault: dict, policy: str = "stop") -> tuple[int, dict, dict, dict]:
    out = tmp_path / name
    rc, s = stack_runner({**BASE, "safety.on_node_loss": policy, "faults": [{"at_cycle": 40, **fault}]}, out)
    assert s is not None, _diag(out)
    got = assert_equals_reference(out)  # the stack equals the reference under the same fault
    assert_no_orphans(out)
    (rec,) = s["faults"]
    return rc, s, got, {"out": out, "rec": rec, "ctrl": decoded(out)["ctrl"]}


def _cycles(rows: list, name: str) -> list[int]:
    return [sig["cycle"] for _, sig in of(rows, name)]


def _emcy(rows: list, node: str, code: int) -> list[dict]:
    return [sig for _, sig in of(rows, f"EMCY_{node.upper()}") if sig["code"] == code]


def test_crash_of_a_joint_controller(stack_runner, tmp_path: Path) -> None:
    # joint_3 dies at cycle 40 (its shell SIGKILLs it once it has written its last DAC code, cycle 39).
    # The coprocessor sees its state missing at once and computes on the last one (EMCY 34); the
    # supervisor finds its heartbeat lost at cycle 88 (its last at 37, 0.1 s = 50 cycles, EMCY 35) and,
    # on_node_loss = "stop", stops the run there.
    rc, s, got, r = _run(stack_runner, tmp_path, "crash", {"kind": "crash", "node": "joint_3"})
    rec, ctrl = r["rec"], r["ctrl"]
    assert rc == 1 and s["exit"]["node_exit_codes"]["joint_3"] == -signal.SIGKILL, _diag(r["out"])
    assert _cycles(ctrl, "JOINT_STATE_J3") == list(range(40))  # the fault happened
    assert np.isfinite(got["u"][:40, 2]).all() and np.isnan(got["u"][40:, 2]).all()
    assert got["state_missing"][40:89, 2].all() and not got["state_missing"][:40].any()
    assert (rec["detected_cycle"], rec["detection_latency_cycles"]) == (40, 0)
    assert rec["detected_by"].startswith("coprocessor")
    assert [d["cycle"] for d in rec["detections"]] == [40, 88]
    assert [(e["cycle"], e["joint"]) for e in _emcy(ctrl, "dynamics", 34)] == [(40, 3)]
    assert [(e["cycle"], e["info"]) for e in _emcy(ctrl, "supervisor", 35)] == [(88, 13)]
    assert rec["stopped_at_cycle"] == 88  # the reaction: the run stopped at the loss
    ran = np.isfinite(got["u"]).any(axis=1)
    assert ran[:89].all() and not ran[89:].any()  # the traces are complete up to the stop
    assert _cycles(ctrl, "SYNC") == list(range(89))
    faults = [e["text"] for e in s["events"] if e["kind"] == "fault"]
    assert faults[0] == "joint_3: heartbeat lost for 51 cycles (0.10 s of run time)"
    assert any(e.get("by") == "launcher" and "joint_3 killed" in e["text"] for e in s["events"])


def test_hang_of_the_coprocessor(stack_runner, tmp_path: Path) -> None:
    # The coprocessor goes silent for 20 cycles: every joint controller misses its torque at its
    # deadline, applies its miss policy (hold) and says so (EMCY 1, then 0 when the torques are back);
    # 20 cycles is less than the watchdog's 100 and the heartbeat timeout's 50, so the run goes on.
    rc, s, got, r = _run(stack_runner, tmp_path, "hang", {"kind": "hang", "node": "dynamics", "cycles": 20})
    rec, ctrl = r["rec"], r["ctrl"]
    assert rc == 0 and s["complete"] is True, _diag(r["out"])
    assert _cycles(ctrl, "TORQUE_CMD") == [*range(40), *range(60, N)]  # silent over 40..59
    miss = got["miss"].astype(bool)
    assert np.flatnonzero(miss.any(axis=1)).tolist() == list(range(40, 60)) and miss[40:60].all()
    assert np.all(got["code"][40:60] == got["code"][39])  # hold: the last good torque
    assert (rec["detected_cycle"], rec["detection_latency_cycles"], rec["back_cycle"]) == (40, 0, 60)
    assert rec["safe_state_cycle"] is None and rec["stopped_at_cycle"] is None
    for j in range(1, 7):
        assert [(e["code"], e["cycle"], e["info"]) for e in of_emcy(ctrl, f"joint_{j}")] == [(1, 40, 0), (0, 60, 20)]


def of_emcy(rows: list, node: str) -> list[dict]:
    return [sig for _, sig in of(rows, f"EMCY_{node.upper()}")]


def test_slow_joint_controller(stack_runner, tmp_path: Path) -> None:
    # joint_4 takes 800 us longer in half the cycles 40..69 (seeded): its state goes out late, the
    # coprocessor's torque passes the 1 ms deadline on the CAN timing model (1166 us instead of 689), and the
    # joints miss.
    fault = {"kind": "slow", "node": "joint_4", "cycles": 30, "extra_us": 800.0, "probability": 0.5}
    rc, _, got, r = _run(stack_runner, tmp_path, "slow", fault)
    rec = r["rec"]
    assert rc == 0, _diag(r["out"])
    cfg = load_config(r["out"] / "config.json")
    slow = [k for k in range(N) if node_plan(cfg, N).slow_us("joint_4", k) > 0]
    assert 5 < len(slow) < 25 and all(40 <= k < 70 for k in slow)
    missed = np.flatnonzero(got["miss"].any(axis=1)).tolist()
    assert missed == slow  # exactly the slow cycles missed
    assert np.all(got["t_done_us"][slow] > 1000.0)
    assert (rec["detected_cycle"], rec["detection_latency_cycles"]) == (slow[0], slow[0] - 40)
    assert _cycles(r["ctrl"], "TORQUE_CMD") == list(range(N))  # late, never lost


def test_restart_of_the_coprocessor(stack_runner, tmp_path: Path) -> None:
    # SIGKILLed at cycle 40, started again by the launcher, it rejoins at cycle 50 (delay 10 cycles,
    # on_node_loss = "continue"): ten torques missing, then the run completes.
    rc, s, got, r = _run(stack_runner, tmp_path, "restart", {"kind": "restart", "node": "dynamics",
                                                              "delay_cycles": 10}, policy="continue")
    rec, ctrl = r["rec"], r["ctrl"]
    assert rc == 0 and s["complete"] is True, _diag(r["out"])
    assert s["exit"]["replaced_exit_codes"] == {"dynamics": [-signal.SIGKILL]}
    assert s["exit"]["node_exit_codes"]["dynamics"] == 0  # the fresh process ended with the run
    assert _cycles(ctrl, "TORQUE_CMD") == [*range(40), *range(50, N)]
    assert np.flatnonzero(got["miss"].any(axis=1)).tolist() == list(range(40, 50))
    assert (rec["detected_cycle"], rec["detection_latency_cycles"]) == (40, 0)
    assert rec["rejoin_cycle"] == 50 and rec["back_cycle"] == 50
    boot = [sig for _, sig in of(ctrl, "HEARTBEAT_DYNAMICS") if sig["state"] == 5]
    assert len(boot) == 1  # the fresh process's boot-up message
    texts = [e["text"] for e in s["events"]]
    assert "dynamics: restarted, rejoins at cycle 50" in texts
    assert any(t.startswith("dynamics restarted (pid") for t in texts)


def test_bus_off_of_a_joint_controller(stack_runner, tmp_path: Path) -> None:
    # joint_2 off the bus over cycles 40..99, plus its recovery (128 x 11 bits: one more cycle at
    # 1 Mbit/s); on_node_loss = "continue". The coprocessor computes on its last state; the supervisor
    # finds its heartbeat lost at 89 and back at 114 (its next heartbeat is due at 113); back on the bus
    # at 101 it says so first (EMCY 33).
    rc, s, got, r = _run(stack_runner, tmp_path, "bus_off", {"kind": "bus_off", "node": "joint_2", "cycles": 60},
                         policy="continue")
    rec, ctrl = r["rec"], r["ctrl"]
    assert rc == 0 and s["complete"] is True, _diag(r["out"])
    assert rec["last_cycle"] == 100 and rec["recovery_cycles"] == 1
    assert _cycles(ctrl, "JOINT_STATE_J2") == [*range(40), *range(101, N)]
    assert np.isnan(got["u"][40:101, 1]).all() and np.isfinite(got["u"][101:, 1]).all()
    assert [d["cycle"] for d in rec["detections"]] == [40, 89]
    assert rec["detection_latency_cycles"] == 0 and rec["back_cycle"] == 101
    assert [(e["code"], e["cycle"]) for e in of_emcy(ctrl, "joint_2")] == [(33, 101)]
    assert [(e["code"], e["cycle"]) for e in of_emcy(ctrl, "supervisor")] == [(35, 89), (36, 114)]
    lost = got["node_lost"][:, 2]  # dynamics, joint_1, joint_2, ...
    assert np.flatnonzero(lost).tolist() == list(range(89, 114))


def test_restart_of_a_joint_controller_in_realtime(stack_runner, tmp_path: Path) -> None:
    # Realtime, on the wall clock: the launcher SIGKILLs joint_3 1 s into the run and starts its row
    # again 0.3 s later; the fresh process says it is up (boot-up heartbeat) and takes the next SYNC.
    # on_node_loss = "continue", a 1 s watchdog and a 2 s heartbeat timeout: the run goes on to its end.
    # A 10 ms period (8 ms deadline) so that this shared 2-core VM keeps up.
    out = tmp_path / "rt_restart"
    over = {"run.trajectory": "step", "trajectory.step_duration_s": 3.0, "run.period_s": 0.01, "plant.substeps": 12,
            "timing.deadline_us": 8000.0, "safety.on_node_loss": "continue", **out_of_reach(),
            "faults": [{"kind": "restart", "node": "joint_3", "at_s": 1.0, "delay_s": 0.3}]}
    rc, s = stack_runner(over, out, mode="realtime")
    assert rc == 0 and s is not None and s["exit"]["reason"] == "run complete", _diag(out)
    assert_no_orphans(out)
    assert s["exit"]["replaced_exit_codes"] == {"joint_3": [-signal.SIGKILL]}
    assert all(c == 0 for c in s["exit"]["node_exit_codes"].values())  # the fresh joint_3 ended with the run
    launcher = [e["text"] for e in s["events"] if e.get("by") == "launcher"]
    assert launcher[0].startswith("joint_3: SIGKILL at ") and launcher[1:] == [
        "joint_3 killed by its fault (exit status -9)", launcher[2]] and launcher[2].startswith("joint_3 restarted")
    ctrl = decoded(out)["ctrl"]
    boot = [t for t, sig in of(ctrl, "HEARTBEAT_JOINT_3") if sig["state"] == 5]
    assert len(boot) == 1
    states = _cycles(ctrl, "JOINT_STATE_J3")
    gap = [k for k in range(states[0], states[-1]) if k not in set(states)]
    assert gap and 80 <= gap[0] and states[-1] == s["cycles"] - 1  # away for a while, then to the end
    (rec,) = s["faults"]
    assert rec["back_cycle"] is not None and rec["back_cycle"] > gap[0] and "rejoin_cycle" not in rec
    assert rec["detected_cycle"] is not None  # the others' deadline, once its state was missing


def test_bus_off_of_the_supervisor_in_realtime_trips_the_sync_watchdog(stack_runner, tmp_path: Path) -> None:
    # The supervisor's CAN controller off the bus 1 s into the run for 0.5 s (50 cycles of 10 ms, and one
    # to recover): no SYNC reaches the joint controllers, whose SYNC watchdogs (20 periods) latch their
    # safe state and say so (EMCY 32), a message the supervisor, off the bus, never gets. Back on the bus
    # (EMCY 33) it releases SYNC again; the controllers' heartbeats now say FAULT, and it e-stops.
    out = tmp_path / "rt_sup_bus_off"
    over = {"run.trajectory": "step", "trajectory.step_duration_s": 3.0, "run.period_s": 0.01, "plant.substeps": 12,
            "timing.deadline_us": 8000.0, **out_of_reach("watchdog"), "safety.watchdog_cycles": 20,
            "faults": [{"kind": "bus_off", "node": "supervisor", "at_s": 1.0, "duration_s": 0.5}]}
    rc, s = stack_runner(over, out, mode="realtime")
    assert rc == 1 and s is not None and "safe state" in s["exit"]["reason"], _diag(out)
    assert_no_orphans(out)
    ctrl = decoded(out)["ctrl"]
    syncs = _cycles(ctrl, "SYNC")
    assert syncs[:100] == list(range(100)) and syncs[100] == 151  # none of 100..150 reached the bus
    for j in range(1, 7):
        lost = [e for e in of_emcy(ctrl, f"joint_{j}") if e["code"] == 32]
        assert len(lost) == 1 and lost[0]["info"] == 20, (j, of_emcy(ctrl, f"joint_{j}"))
    nodes = {n["name"]: n for n in s["nodes"]}
    assert all(nodes[f"joint_{j}"]["safe_state_cycle"] == 99 for j in range(1, 7))  # the last SYNC they had
    assert [(e["code"], e["cycle"]) for e in of_emcy(ctrl, "supervisor")] == [(33, 151)]
    texts = [e["text"] for e in s["events"] if e["kind"] == "fault"]
    assert texts and "heartbeat says FAULT (in its safe state)" in texts[0], texts
    assert not [e for e in s["events"] if e.get("code") == 32]  # the EMCY 32s never reached it


def test_hang_of_the_coprocessor_in_realtime(stack_runner, tmp_path: Path) -> None:
    # Realtime: the launcher SIGSTOPs the coprocessor 1 s into the run and SIGCONTs it 0.3 s later (30
    # periods of 10 ms). Meanwhile every joint controller misses its torques at the deadline and holds its
    # last code; 30 misses are fewer than the watchdog's 100 and the heartbeat timeout is 2 s, so the run
    # goes on and completes once the torques are back.
    out = tmp_path / "rt_hang"
    over = {"run.trajectory": "step", "trajectory.step_duration_s": 3.0, "run.period_s": 0.01, "plant.substeps": 12,
            "timing.deadline_us": 8000.0, **out_of_reach(),
            "faults": [{"kind": "hang", "node": "dynamics", "at_s": 1.0, "duration_s": 0.3}]}
    rc, s = stack_runner(over, out, mode="realtime")
    assert rc == 0 and s is not None and s["exit"]["reason"] == "run complete", _diag(out)
    assert_no_orphans(out)
    launcher = [e["text"] for e in s["events"] if e.get("by") == "launcher"]
    assert [t.split(" at ")[0] for t in launcher] == ["dynamics: SIGSTOP", "dynamics: SIGCONT"], launcher
    missed = np.flatnonzero(np.load(out / "traces.npz")["miss"].any(axis=1)).tolist()
    runs: list[list[int]] = []  # runs of consecutive missed cycles
    for k in missed:
        if runs and k == runs[-1][1] + 1:
            runs[-1][1] = k
        else:
            runs.append([k, k])
    longest = max(runs, key=lambda r: r[1] - r[0])
    assert longest[0] >= 95 and longest[1] - longest[0] + 1 >= 20, (missed, runs)  # the hang, in cycles
    (rec,) = s["faults"]
    assert rec["detected_cycle"] is not None and rec["detected_cycle"] >= 100 and rec["back_cycle"] is not None
    assert rec["safe_state_cycle"] is None  # fewer misses than the watchdog's
    decoded(out)  # the logs read back


def test_two_node_faults_under_ijc1(stack_runner, tmp_path: Path) -> None:
    # Under IJC1 the coprocessor computes nothing (its cycle is SYNC and its heartbeat): restarted at 40
    # for 70 cycles, and joint_5 crashed at 60, on_node_loss = "continue". The supervisor finds both lost
    # by their heartbeats (74 and 86), the coprocessor rejoins at 110, the run completes without joint_5.
    out = tmp_path / "two"
    faults = [{"kind": "restart", "node": "dynamics", "at_cycle": 40, "delay_cycles": 70},
              {"kind": "crash", "node": "joint_5", "at_cycle": 60}]
    rc, s = stack_runner({**BASE, "run.scheme": "IJC1", "safety.on_node_loss": "continue", "faults": faults}, out)
    assert rc == 0 and s is not None, _diag(out)
    got = assert_equals_reference(out)
    assert_no_orphans(out)
    assert [r["detected_cycle"] for r in s["faults"]] == [74, 86]
    assert np.flatnonzero(np.isnan(got["u"][:, 4])).tolist() == list(range(60, N))
    ctrl = decoded(out)["ctrl"]
    assert [(e["code"], e["cycle"], e["info"]) for e in of_emcy(ctrl, "supervisor")] == [
        (35, 74, 2), (35, 86, 15), (36, 108, 2)]  # lost, lost, and the coprocessor back (its rejoin)
    hb = [sig["state"] for _, sig in of(ctrl, "HEARTBEAT_DYNAMICS")]
    assert hb.count(5) == 1  # one boot-up
    assert s["exit"]["replaced_exit_codes"] == {"dynamics": [-signal.SIGKILL]}
    assert s["exit"]["node_exit_codes"]["joint_5"] == -signal.SIGKILL
