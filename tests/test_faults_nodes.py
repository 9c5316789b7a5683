"""Node and bus-off faults without the stack: the restart policy (`safety.on_node_loss`) through
`hil simulate`, the plan's arithmetic, the joint controllers' SYNC watchdog, the launcher's realtime
schedule, the bus-off gate, and the bad configs (exit 2 naming the key). The stack runs of each kind are
in tests/test_stack_node_faults.py, the realtime SIGKILL in tests/test_stack.py."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from hil.cli import main
from hil.config import load_config
from hil.faults.nodes import Gate, NodePlan, heartbeat_detection, node_plan
from hil.node import COMMANDS, STATES
from hil.sim.build import build_node, load_run
from hil.sim.reference import simulate
from hil.stack.launcher import _fault_schedule

DEFAULT = Path(__file__).parents[1] / "configs" / "default.toml"
CRASH = '[[faults]]\nkind = "crash"\nnode = "joint_3"\nat_cycle = 40\n'
RESTART = '[[faults]]\nkind = "restart"\nnode = "joint_3"\nat_cycle = 40\ndelay_cycles = 80\n'


def _cfg(tmp_path: Path, faults: str, safety: str = "", run: str = "", timing: str = "heartbeat_timeout_s = 0.1"):
    p = tmp_path / "c.toml"
    p.write_text(f'base = "{DEFAULT}"\n[run]\ntrajectory = "step"\n{run}\n[trajectory]\nstep_duration_s = 0.3\n'
                 f"[timing]\n{timing}\n[safety]\n{safety}\n{faults}")
    return p


def _ran(tr) -> int:
    return int(np.isfinite(tr["u"]).any(axis=1).sum())


# -- the restart policy ------------------------------------------------------------------------------------

def test_on_node_loss_stop_ends_the_run_at_the_heartbeat_loss(tmp_path: Path) -> None:
    tr = simulate(load_config(_cfg(tmp_path, CRASH, 'on_node_loss = "stop"')))
    assert _ran(tr) == 89  # found lost at the end of cycle 88 (its last heartbeat was due at 37)
    s = tr.summary()
    assert [e["text"] for e in s["events"] if e["kind"] == "run"][-1] == "stop: joint_3 lost"
    (rec,) = s["faults"]
    assert rec["stopped_at_cycle"] == 88 and [d["cycle"] for d in rec["detections"]] == [40, 88]


def test_on_node_loss_continue_runs_degraded_to_the_end(tmp_path: Path) -> None:
    tr = simulate(load_config(_cfg(tmp_path, CRASH, 'on_node_loss = "continue"')))
    assert _ran(tr) == 151
    assert np.isnan(tr["u"][40:, 2]).all() and np.isfinite(np.delete(tr["u"], 2, axis=1)).all()
    assert tr["state_missing"][40:, 2].all()  # the coprocessor on joint 3's last state throughout
    assert np.all(tr["tau_cmd"][40:, 2] == tr["tau_cmd"][39, 2])  # its DAC latched the last code
    texts = [e["text"] for e in tr.summary()["events"] if e["kind"] == "run"]
    assert "joint_3 lost: continuing degraded" in texts and texts[-1] == "stop: done"
    assert tr["node_lost"][88:150, 3].all() and not tr["node_lost"][:88].any()  # (none judged after the last)


def test_on_node_loss_pause_cannot_wait_for_a_node_that_is_not_restarting(tmp_path: Path) -> None:
    tr = simulate(load_config(_cfg(tmp_path, CRASH, 'on_node_loss = "pause"')))
    assert _ran(tr) == 89
    faults = [e["text"] for e in tr.summary()["events"] if e["kind"] == "fault"]
    assert faults[-1] == "joint_3 lost: a pause would wait for ever (it is not restarting)"


@pytest.mark.parametrize(("policy", "rejoin"), [("continue", 120), ("pause", 90)])
def test_a_restarted_node_rejoins_after_its_delay_or_after_the_pause(tmp_path: Path, policy: str, rejoin: int) -> None:
    # Restarted 80 cycles after its crash at 40. Continue: it rejoins at 120, the run going on without
    # it meanwhile. Pause: the run is held at its loss (cycle 88) until the fresh process is up, and it
    # rejoins at 90 (the cycle after the one the pause held back).
    cfg = load_config(_cfg(tmp_path, RESTART, f'on_node_loss = "{policy}"'))
    tr = simulate(cfg)
    assert _ran(tr) == 151
    u3 = np.isfinite(tr["u"][:, 2])
    assert np.flatnonzero(~u3).tolist() == list(range(40, rejoin))
    (rec,) = tr.summary()["faults"]
    assert rec["rejoin_cycle"] == rejoin == rec["back_cycle"] and rec["last_cycle"] == rejoin - 1
    texts = [e["text"] for e in tr.summary()["events"]]
    assert f"joint_3: restarted, rejoins at cycle {rejoin}" in texts
    assert ("joint_3 lost: paused until it is back" in texts) is (policy == "pause")
    # The fresh controller starts from nothing: no previous count, so its first velocity estimate is 0.
    assert tr["qd_est"][rejoin, 2] == 0.0


def test_the_lockstep_heartbeat_loss_is_where_the_plan_says(tmp_path: Path) -> None:
    cfg, _, traj = load_run(load_config(_cfg(tmp_path, CRASH)))
    # joint_3's heartbeats are due when (k + 13) % 25 == 0: its last before 40 is at 37; 0.1 s is 50 cycles.
    assert heartbeat_detection(cfg, "joint_3", 40) == 37 + 50 + 1
    plan = node_plan(cfg, traj.n_steps)
    assert plan.away("joint_3", 40) and not plan.away("joint_3", 39) and plan.kill_cycle("joint_3") == 40
    assert not plan.away("joint_2", 40) and plan.rejoins() == {}


def test_in_realtime_the_peers_do_not_use_the_plan(tmp_path: Path) -> None:
    cfg, _, traj = load_run(load_config(_cfg(tmp_path, CRASH, run='mode = "realtime"')))
    plan = NodePlan(cfg, traj.n_steps)
    assert not plan.away("joint_3", 50) and plan.kill_cycle("joint_3") is None and plan.own("joint_3") == ()


# -- realtime: the launcher's schedule, the SYNC watchdog -----------------------------------------------------

def test_the_launchers_realtime_schedule(tmp_path: Path) -> None:
    faults = ('[[faults]]\nkind = "restart"\nnode = "joint_2"\nat_s = 0.2\ndelay_s = 0.25\n'
              '[[faults]]\nkind = "hang"\nnode = "dynamics"\nat_s = 0.1\nduration_s = 0.05\n'
              '[[faults]]\nkind = "crash"\nnode = "supervisor"\nat_s = 0.12\n')
    cfg, _, traj = load_run(load_config(_cfg(tmp_path, faults, run='mode = "realtime"')))
    sched = _fault_schedule(cfg, node_plan(cfg, traj.n_steps))
    assert [(round(t, 6), a, n) for t, a, n in sched] == [
        (0.1, "stop", "dynamics"), (0.12, "kill", "supervisor"), (0.15, "cont", "dynamics"),
        (0.2, "kill", "joint_2"), (0.45, "start", "joint_2")]


def _feed(node, name: str, now: float, **signals: float) -> list:
    return node.handlers[name](node.codec.frame(name)(**signals), now)


def test_the_sync_watchdog_latches_the_safe_state_and_holds_it_on_its_own_clock() -> None:
    cfg = load_config().with_overrides(run={"mode": "realtime", "scheme": "IJC1", "trajectory": "step"},
                                       trajectory={"step_duration_s": 0.1}, safety={"watchdog_cycles": 10})
    eff, arm, traj = load_run(cfg)
    jc = build_node("joint_2", eff, arm, traj)
    T = jc.T
    _feed(jc, "RUN_CONTROL", 0.0, command=COMMANDS["START"], state=STATES["RUN"], n_cycles=jc.n_cycles, seed=0)
    _feed(jc, "ENCODER_J2", 0.0, cycle=0, count=100)
    _feed(jc, "SETPOINT_J2", 0.0, cycle=0, q_d=0.0, qd_d=0.0, qdd_d=0.0)
    assert [f.NAME for f in _feed(jc, "SYNC", 0.0, cycle=0)] == ["JOINT_STATE_J2", "DAC_J2"]
    assert jc.cycle_timer() == pytest.approx(10 * T)  # the SYNC watchdog: 10 periods
    assert jc.on_cycle_timer(10 * T - 1e-6) == []
    out = jc.on_cycle_timer(10 * T)
    dac, emcy = (next(f for f in out if f.NAME == n) for n in ("DAC_J2", "EMCY_JOINT_2"))
    assert (emcy.code, emcy.cycle, emcy.joint) == (32, 10, 2) and jc.safe and jc.safe_cycle == 0
    assert dac.cycle == 10 and dac.code == jc._safe_code(jc.q_hold)
    assert jc.cycle_timer() == pytest.approx(11 * T)  # it holds the safe state every period itself
    out = jc.on_cycle_timer(11 * T)
    assert [(f.NAME, f.cycle) for f in out] == [("DAC_J2", 11)]  # said once, held every period
    # The supervisor takes a joint's SYNC-watchdog safe state as it takes the torque watchdog's: e-stop.
    sup = build_node("supervisor", eff, arm, traj)
    for p in sup.peers:
        _feed(sup, f"HEARTBEAT_{p.upper()}", 0.0, state=STATES["READY"], counter=1)
    sup.idle(0.0)
    out = _feed(sup, "EMCY_JOINT_2", 0.3, code=32, cycle=10, joint=2, info=10)
    assert [f.NAME for f in out] == ["RUN_CONTROL"] and sup.state == "FAULT"
    assert sup.events[-3]["text"] == "joint_2: watchdog: no SYNC, safe state"


def test_the_bus_off_gate_drops_the_window_and_says_it_is_back(tmp_path: Path) -> None:
    faults = '[[faults]]\nkind = "bus_off"\nnode = "joint_1"\nat_cycle = 10\ncycles = 5\n'
    cfg, arm, traj = load_run(load_config(_cfg(tmp_path, faults, run='mode = "realtime"')))
    plan = node_plan(cfg, traj.n_steps)
    jc = build_node("joint_1", cfg, arm, traj)
    gate = Gate(plan, "joint_1", jc)
    assert gate.windows == ((10, 15),)  # 5 cycles, and one to recover (1408 bits at 1 Mbit/s < 2 ms)
    sync = jc.codec.frame("SYNC")
    assert gate.inbound(sync(cycle=9)) and not gate.inbound(sync(cycle=12))
    state = jc.codec.frame("JOINT_STATE_J1")
    assert gate.outbound([state(cycle=15, enc_count=0, qd_est=0.0, u=0.0)]) == []
    out = gate.outbound([state(cycle=16, enc_count=0, qd_est=0.0, u=0.0)])
    assert [(f.NAME, getattr(f, "code", None), f.cycle) for f in out] == [("EMCY_JOINT_1", 33, 16),
                                                                           ("JOINT_STATE_J1", None, 16)]
    assert gate.outbound([state(cycle=17, enc_count=0, qd_est=0.0, u=0.0)])[0].NAME == "JOINT_STATE_J1"  # once
    assert gate.inbound(jc.codec.frame("RUN_CONTROL")(command=3, state=3, n_cycles=1, seed=0))  # always


# -- bad configs ---------------------------------------------------------------------------------------------

@pytest.mark.parametrize(
    ("faults", "key"),
    [
        ('[[faults]]\nkind = "crash"\nnode = "joint_9"\nat_cycle = 5\n', "faults.0.node"),
        ('[[faults]]\nkind = "crash"\nnode = "joint_1"\nat_s = -0.5\n', "faults.0.crash.at_s"),
        ('[[faults]]\nkind = "hang"\nnode = "joint_1"\nat_cycle = 0\n', "faults.0.at_cycle"),
        ('[[faults]]\nkind = "crash"\nnode = "supervisor"\nat_cycle = 5\n', "faults.0.node"),
        ('[[faults]]\nkind = "crash"\nnode = "joint_1"\nat_cycle = 5\ncycles = 3\n', "faults.0.crash.cycles"),
        ('[[faults]]\nkind = "crash"\nnode = "joint_1"\nat_cycle = 5\nprobability = 0.5\n',
         "faults.0.crash.probability"),
        ('[[faults]]\nkind = "restart"\nnode = "joint_1"\nat_cycle = 5\n', "faults.0.restart.delay_s"),
        ('[[faults]]\nkind = "restart"\nnode = "joint_1"\nat_cycle = 5\ndelay_s = 0.001\n', "faults.0.delay_s"),
        ('[[faults]]\nkind = "restart"\nnode = "supervisor"\nat_cycle = 5\ndelay_s = 1.0\n[run]\nmode = "realtime"\n',
         "faults.0.node"),
        ('[[faults]]\nkind = "hang"\nnode = "plant"\nat_cycle = 5\n', "faults.0.node"),
        ('[[faults]]\nkind = "slow"\nnode = "joint_1"\nextra_us = -5.0\n', "faults.0.slow.extra_us"),
        ('[[faults]]\nkind = "slow"\nnode = "joint_1"\nextra_us = 5.0\nprobability = 1.5\n',
         "faults.0.slow.probability"),
        ('[[faults]]\nkind = "bus_off"\nnode = "joint_1"\nat_cycle = 5\n[[faults]]\nkind = "hang"\n'
         'node = "joint_1"\nat_cycle = 50\n', "faults.1.node"),
        ('[[faults]]\nkind = "hang"\nnode = "joint_1"\nat_cycle = 5\n[timing]\nheartbeat_timeout_s = 0.04\n',
         "timing.heartbeat_timeout_s"),
        ('[safety]\non_node_loss = "shrug"\n', "safety.on_node_loss"),
        ("".join(f'[[faults]]\nkind = "hang"\nnode = "joint_{j}"\nat_cycle = {10 + j}\ncycles = 20\n'
                 for j in range(1, 7)), "faults.5.node"),
    ],
    ids=["unknown-role", "negative-time", "at-cycle-0", "supervisor-in-lockstep", "crash-with-length",
         "crash-probability", "restart-without-delay", "restart-delay-under-2-cycles", "restart-supervisor",
         "plant", "negative-extra", "probability-above-1", "two-absences", "heartbeat-timeout-too-short",
         "unknown-policy", "every-joint-away"],
)
def test_bad_node_fault_configs_exit_2_naming_the_key(tmp_path: Path, capsys: pytest.CaptureFixture, faults: str,
                                                      key: str) -> None:
    p = tmp_path / "bad.toml"
    p.write_text(f'base = "{DEFAULT}"\n{faults}')
    assert main(["simulate", str(p), "--out", str(tmp_path / "never")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and key in err[0], err
    assert not (tmp_path / "never" / "summary.json").exists()


def _rt_supervisor(policy: str):
    cfg = load_config().with_overrides(run={"mode": "realtime", "trajectory": "step"},
                                       trajectory={"step_duration_s": 2.0}, timing={"heartbeat_timeout_s": 0.5},
                                       safety={"on_node_loss": policy, "pause_timeout_s": 1.0})
    eff, arm, traj = load_run(cfg)
    sup = build_node("supervisor", eff, arm, traj)
    for p in sup.peers:
        _feed(sup, f"HEARTBEAT_{p.upper()}", 0.0, state=STATES["READY"], counter=1)
    sup.idle(0.0)
    return sup


def _drive(sup, t0: float, t1: float, beating: list[str]) -> list:
    """The realtime supervisor's timers from t0 to t1 (1 ms steps), the `beating` peers' heartbeats every 0.1 s."""
    out, t = [], t0
    while t < t1 and not sup.finished:
        if round(t * 1000) % 100 == 0:
            for p in beating:
                _feed(sup, f"HEARTBEAT_{p.upper()}", t, state=STATES["RUN"], counter=2)
        if sup.cycle_timer() <= t:
            out += sup.on_cycle_timer(t)
        t += 0.001
    return out


@pytest.mark.parametrize("policy", ["pause", "continue"])
def test_realtime_node_loss_pauses_or_continues_and_a_restart_resumes(policy: str) -> None:
    sup = _rt_supervisor(policy)
    others = [p for p in sup.peers if p != "dynamics"]
    out = _drive(sup, 0.0, 0.6, others)  # the coprocessor's last heartbeat was at 0.0: lost after 0.5 s
    lost = [f for f in out if f.NAME == "EMCY_SUPERVISOR"]
    assert [(f.code, f.info) for f in lost] == [(35, 2)] and "dynamics" in sup.lost and not sup.finished
    # The node_lost trace, from the loss on (paused: no cycle after it; continuing: every one).
    assert np.flatnonzero(sup.lost_tr[:, 0]).tolist() == list(range(sup.lost["dynamics"], sup.cycle + 1))
    k = sup.cycle
    _drive(sup, 0.6, 0.8, others)
    if policy == "pause":
        assert sup.paused_since is not None and sup.cycle == k  # no SYNC while paused
    else:
        assert sup.paused_since is None and sup.cycle > k + 50  # degraded, but running
    k = sup.cycle
    out = _feed(sup, "HEARTBEAT_DYNAMICS", 0.8, state=STATES["BOOT"], counter=1)  # a restarted coprocessor
    assert [(f.code, f.info) for f in out if f.NAME == "EMCY_SUPERVISOR"] == [(36, 2)] and not sup.lost
    assert sup.paused_since is None
    _drive(sup, 0.8, 0.9, [*others, "dynamics"])
    assert sup.cycle >= k + 40  # the schedule goes on (resumed where it paused)
    texts = [e["text"] for e in sup.events if e["kind"] == "run"]
    assert ("dynamics lost: paused until it is back" in texts) is (policy == "pause")
    assert "dynamics: heartbeat back (BOOT)" in texts


def test_a_realtime_pause_that_outlasts_its_timeout_stops_the_run() -> None:
    sup = _rt_supervisor("pause")
    _drive(sup, 0.0, 2.0, [p for p in sup.peers if p != "dynamics"])
    assert sup.finished and sup.state == "FAULT"
    assert [e["text"] for e in sup.events if e["kind"] == "run"][-1] == "stop: pause timed out"


def _sleeper() -> None:
    import time

    time.sleep(60)


def test_a_late_launcher_records_the_kill_before_the_restart(tmp_path: Path) -> None:
    # A launcher woken past both the kill and the start (a loaded machine: CI saw it once) still records
    # the planned death, then starts the row again; the old process is not left to the run's end.
    from hil.stack.launcher import Stack

    cfg = load_config(_cfg(tmp_path, '[[faults]]\nkind = "restart"\nnode = "joint_3"\nat_s = 0.1\ndelay_s = 0.05\n',
                           run='mode = "realtime"'))
    stack = Stack(cfg, tmp_path)
    old = stack.ctx.Process(target=_sleeper, daemon=True)
    old.start()
    stack.procs["joint_3"] = old
    import time

    stack.t_start = time.monotonic()
    started: list[tuple[str, int]] = []
    stack.restart = lambda name, rejoin: started.append((name, len(stack.events)))  # type: ignore[method-assign]
    stack._inject(0.2)
    assert [e["text"] for e in stack.events] == ["joint_3: SIGKILL at 0.200 s",
                                                  "joint_3 killed by its fault (exit status -9)"]
    assert started == [("joint_3", 2)] and old.pid in stack.handled and not old.is_alive()
    assert all(0.0 <= e["wall_s"] < 5.0 for e in stack.launcher_events())  # timed from START
