"""The multi-process stack (`hil run`) end to end: nine OS processes on the CAN buses.

Every run goes through the `stack_runner` fixture (tests/conftest.py), which starts `hil run` in a
subprocess inside the private network namespace. Runs are kept short (step trajectories of 31-251
cycles; the failure runs are cut short) except the one default T1 run (1751 cycles).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import out_of_reach, wait_for_syncs
from conftest import run_diagnostics as _diag

from hil.bus.codec import Codec
from hil.bus.log import read_log
from hil.config import SCHEMES, load_config
from hil.control.laws import parse_scheme
from hil.sim import trace
from hil.sim.reference import simulate
from hil.stack.launcher import POLLER, PROC_TITLE

pytestmark = pytest.mark.stack

JOINTS = [f"joint_{j}" for j in range(1, 7)]
NODES = {"supervisor", "dynamics", *JOINTS, "plant"}
BUSES = ("ctrl", "wiring")
STEP = {"run.trajectory": "step"}
CODEC = Codec()


# -- helpers ---------------------------------------------------------------------------------------------



def decoded(out: Path) -> dict[str, list[tuple[float, str, dict]]]:
    """Every frame of DIR/ctrl.log and DIR/wiring.log decoded with the DBC codec (ranges checked)."""
    frames: dict[str, list[tuple[float, str, dict]]] = {}
    for b in BUSES:
        rows = []
        for msg in read_log(out / f"{b}.log"):
            name, sig = CODEC.decode(msg)  # raises FrameError on an unknown id, a bad length or a value out of range
            assert msg.channel == b
            assert name == "RUN_CONTROL" or CODEC.bus_of(name) == b, f"{name} logged on bus {b}"
            rows.append((msg.timestamp, name, sig))
        frames[b] = rows
    return frames


def of(rows: list[tuple[float, str, dict]], name: str) -> list[tuple[float, dict]]:
    return [(t, sig) for t, n, sig in rows if n == name]


def assert_equals_reference(out: Path) -> dict[str, np.ndarray]:
    """The stack's traces.npz equals `simulate()` of the run's effective config, array by array."""
    cfg = load_config(out / "config.json")
    ref = simulate(cfg).arrays
    got = trace.load(out / trace.TRACES_FILE)
    common = set(ref) & set(got)
    assert {"q_true", "qd_true", "enc", "code", "u", "qd_est", "tau_ct", "t_done_us", "miss"} <= common
    for key in sorted(common):
        assert got[key].shape == ref[key].shape, key
        if not np.array_equal(got[key], ref[key], equal_nan=True):
            where = np.argwhere(~np.isclose(got[key], ref[key], rtol=0, atol=0, equal_nan=True))
            pytest.fail(f"{key}: the stack differs from the reference, first at {where[:5].tolist()}")
    return got


def shell_processes(out: Path) -> dict[int, list[str]]:
    """Live processes of this run (the launcher titles each child `hil-node ROLE --out DIR`), from /proc."""
    found = {}
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            argv = (d / "cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        args = [w for a in argv if a for w in a.decode(errors="replace").split()]
        if args[:1] == [PROC_TITLE] and str(out) in args:
            found[int(d.name)] = args
    return found


def node_stats(summary: dict) -> dict[str, dict]:
    return {n["name"]: n for n in summary["nodes"]}


def assert_no_orphans(out: Path) -> None:
    left = shell_processes(out)
    assert not left, f"orphaned node processes: {left}"


# -- 1. the default run ------------------------------------------------------------------------------------

def test_default_run_equals_reference_and_logs_decode(stack_runner, tmp_path: Path) -> None:
    out = tmp_path / "default"
    rc, s = stack_runner({}, out)
    assert rc == 0, _diag(out)
    for f in ("summary.json", "traces.npz", "ctrl.log", "wiring.log", "config.json"):
        assert (out / f).is_file(), f
    n = 1751
    assert s["scheme"] == "CT3" and s["trajectory"] == "T1" and s["mode"] == "lockstep"
    assert s["cycles"] == n and s["complete"] is True
    assert s["exit"]["status"] == 0 and set(s["exit"]["node_exit_codes"].values()) == {0}
    for key in ("max_pos_error_rad", "max_vel_error_rad_s"):
        assert len(s[key]) == 6 and all(np.isfinite(s[key]))
    assert max(s["max_pos_error_rad"]) > 0.0  # the arm moved and was tracked
    # Every bus reports its load per cycle; the control bus fits 70 % of each 2 ms cycle.
    load = trace.load(out / "bus_load.npz")
    for b in ("ctrl", "wiring"):
        assert load[f"bus_load_{b}"].shape == (n - 1,)  # each cycle closed by the next one's first frame
    assert 0.4 < load["bus_load_ctrl"].min() and load["bus_load_ctrl"].max() < 0.7
    assert s["bus"]["ctrl"]["max"] < 0.7

    nodes = node_stats(s)
    assert len(s["nodes"]) == 9 and set(nodes) == NODES
    pids = [nd["pid"] for nd in s["nodes"]]
    assert all(type(p) is int for p in pids) and len(set(pids)) == 9
    for nd in s["nodes"]:
        assert nd["cycles"] == n, nd["name"]
        for key in ("lateness_us", "exec_us"):
            assert set(nd[key]) == {"p50", "p99", "p99.9", "max"}
        assert nd["misses"] == 0 and nd["bad_frames"] == 0
        assert set(nd["miss_policy"]) == {"hold", "ijc", "zero"}

    d = s["deadline"]
    assert d["applies"] is True and d["cycles"] == n and d["misses"] == 0 and d["miss_rate"] == 0.0
    assert set(d["lateness_us"]) == set(d["torque_latency_us"]) == {"p50", "p99", "p99.9", "max"}
    assert 0 < d["torque_latency_us"]["max"] < d["deadline_us"]

    frames = decoded(out)
    for b in BUSES:
        ld = s["bus"][b]
        assert 0.0 < ld["mean"] <= ld["p99"] <= ld["max"] < 1.0, (b, ld)
        assert ld["frames"] == len(frames[b])  # the tap logged every frame it counted
        assert ld["cycles"] >= n - 1

    # Lockstep is the reference simulation, bit for bit.
    tr = assert_equals_reference(out)

    # The bus logs carry exactly the run that the traces record.
    ctrl, wiring = frames["ctrl"], frames["wiring"]
    assert [sig["cycle"] for _, sig in of(ctrl, "SYNC")] == list(range(n))
    dac = np.full((n, 6), np.nan)
    for j in range(6):
        for _, sig in of(wiring, f"DAC_J{j + 1}"):
            assert np.isnan(dac[sig["cycle"], j]), "one DAC frame per joint and cycle"
            dac[sig["cycle"], j] = sig["code"]
    assert np.array_equal(dac, tr["code"])
    torque = of(ctrl, "TORQUE_CMD")
    assert [sig["cycle"] for _, sig in torque] == list(range(n))
    assert np.array_equal(np.array([[sig[f"tau_code_{j}"] for j in range(1, 7)] for _, sig in torque]), tr["code"])
    assert np.array_equal(np.array([sig["t_done_us"] for _, sig in torque]), np.round(tr["t_done_us"]))
    for j in range(6):
        enc = {}
        for _, sig in of(wiring, f"ENCODER_J{j + 1}"):
            if sig["cycle"] == 0:  # published until the run starts, the arm at rest
                assert sig["count"] == tr["enc"][0, j]
            else:
                assert sig["cycle"] not in enc
                enc[sig["cycle"]] = sig["count"]
        assert sorted(enc) == list(range(1, n + 1))
        assert np.array_equal([enc[k] for k in range(1, n)], tr["enc"][1:, j])
        state = of(ctrl, f"JOINT_STATE_J{j + 1}")
        assert [sig["cycle"] for _, sig in state] == list(range(n))
        assert np.array_equal([sig["u"] for _, sig in state], tr["u"][:, j].astype(np.float32))
        sp = {sig["cycle"]: sig["q_d"] for _, sig in of(ctrl, f"SETPOINT_J{j + 1}")}
        assert sorted(sp) == list(range(n))
        assert np.array_equal([sp[k] for k in range(n)], tr["q_d"][:, j].astype(np.float32))
    commands = [sig["command"] for _, sig in of(ctrl, "RUN_CONTROL")]
    assert commands == [2, 3, 4]  # START, STOP, SHUTDOWN
    assert [sig["command"] for _, sig in of(wiring, "RUN_CONTROL")] == commands  # they reach the plant too
    texts = [e["text"] for e in s["events"] if e["kind"] == "run"]
    assert texts == [f"start: {n} cycles", "stop: done"]


# -- 2. determinism, and 5a. a slow, jittery dynamics model in lockstep ------------------------------------

def test_lockstep_is_deterministic_with_seeded_compute_jitter(stack_runner, tmp_path: Path) -> None:
    # 460 us +- 100 us of modeled compute puts the torque at the 1000 us deadline on average
    # (the bus frames take 539 us), so which cycles miss depends on the seeded jitter.
    over = {**STEP, "trajectory.step_duration_s": 0.2, "run.seed": 7,
            "timing.dynamics_compute_us": 460.0, "timing.dynamics_jitter_us": 100.0}
    runs = []
    for name in ("a", "b"):
        out = tmp_path / name
        rc, s = stack_runner(over, out)
        assert rc == 0, _diag(out)
        runs.append((s, trace.load(out / trace.TRACES_FILE)))
    (sa, ta), (sb, tb) = runs
    assert set(ta) == set(tb)
    for key in ta:
        assert np.array_equal(ta[key], tb[key], equal_nan=True), key
    assert sa["deadline"] == sb["deadline"]
    assert sa["max_pos_error_rad"] == sb["max_pos_error_rad"]

    assert_equals_reference(tmp_path / "a")
    ref = simulate(load_config(tmp_path / "a" / "config.json")).summary()
    n = sa["cycles"]
    assert n == 101
    misses = sa["deadline"]["misses"]
    assert 0 < misses < n
    assert misses == ref["deadline"]["misses"]
    nodes = node_stats(sa)
    for j in JOINTS:  # every joint judges the same TORQUE_CMD, and applies the configured policy
        assert nodes[j]["misses"] == misses and nodes[j]["miss_policy"]["hold"] == misses
    assert sa["deadline"]["joint_misses"] == [misses] * 6


# -- 3. all nine schemes -------------------------------------------------------------------------------------

@pytest.mark.parametrize("scheme", SCHEMES)
def test_every_scheme_runs_and_equals_reference(stack_runner, tmp_path: Path, scheme: str) -> None:
    out = tmp_path / scheme
    rc, s = stack_runner({**STEP, "trajectory.step_duration_s": 0.2}, out, scheme=scheme)
    assert rc == 0, _diag(out)
    assert s["scheme"] == scheme and s["cycles"] == 101
    assert_equals_reference(out)
    uses = parse_scheme(scheme).uses_dynamics
    assert s["deadline"]["applies"] is uses
    ctrl = decoded(out)["ctrl"]
    assert len(of(ctrl, "TORQUE_CMD")) == (101 if uses else 0)
    assert len(of(ctrl, "SYNC")) == 101


def test_single_group_filtering_equals_reference(stack_runner, tmp_path: Path) -> None:
    """`filtering = "single"`: one multicast group a bus, so every node reads every frame on it, its own
    echoes included, and has no mailbox. The shell's readers must drop the echoes, skip the frames the node
    does not take, and still give the reference's traces bit for bit."""
    out = tmp_path / "single"
    over = {**STEP, "trajectory.step_duration_s": 0.2, "bus.ctrl.filtering": "single",
            "bus.wiring.filtering": "single"}
    rc, s = stack_runner(over, out)
    assert rc == 0, _diag(out)
    assert s["cycles"] == 101
    assert_equals_reference(out)
    joint = json.loads((out / "nodes" / "joint_1.json").read_text())
    # It saw the other controllers' frames (and its own echoes) and let them go.
    assert joint["bus"]["ctrl"]["fast_dropped"] > 0 and joint["bus"]["ctrl"]["fast_received"] > 2 * 101


# -- 4. realtime -------------------------------------------------------------------------------------------

def test_realtime_run_reports_deadlines(stack_runner, tmp_path: Path) -> None:
    out = tmp_path / "rt"
    # About what is reported, whatever the machine's speed: no detection can stop it (a 2 ms realtime run on
    # a loaded 2-core VM misses many deadlines, and a long run of misses would trip the watchdogs).
    rc, s = stack_runner({**STEP, "trajectory.step_duration_s": 0.5, **out_of_reach()}, out, mode="realtime")
    assert rc == 0, _diag(out)
    n = 251
    assert s["mode"] == "realtime" and s["cycles"] == n and s["exit"]["status"] == 0
    d = s["deadline"]
    assert d["applies"] is True and d["deadline_us"] == 1000.0
    assert 0 <= d["misses"] <= n and d["miss_rate"] == pytest.approx(d["misses"] / n)
    assert 0 <= d["cycles"] <= n and len(d["joint_misses"]) == 6
    for key in ("lateness_us", "torque_latency_us"):
        assert set(d[key]) == {"p50", "p99", "p99.9", "max"}
        assert all(v is None or v >= 0 for v in d[key].values())
    assert sum(d["histogram"]["counts"]) <= d["cycles"]
    nodes = node_stats(s)
    assert set(nodes) == NODES
    sup = nodes["supervisor"]
    assert sup["cycles"] == n  # it released every cycle on its 2 ms schedule...
    assert sup["lateness_us"]["p50"] is not None and sup["lateness_us"]["p50"] >= 0  # ...measured how late
    for j in JOINTS:  # every joint computed every SYNC (the STOP never overtakes the last SYNCs)
        assert nodes[j]["cycles"] == n, (j, nodes[j])
        assert sum(nodes[j]["miss_policy"].values()) == nodes[j]["misses"]
    ctrl = decoded(out)["ctrl"]
    assert [sig["cycle"] for _, sig in of(ctrl, "SYNC")] == list(range(n))
    tr = trace.load(out / trace.TRACES_FILE)
    assert tr["q_d"].shape == (n, 6) and tr["code"].shape == (n, 6)


# -- 5b. a slow dynamics model in realtime: the modeled compute time is spent for real ----------------------

def test_realtime_slow_dynamics_misses_and_applies_policy(stack_runner, tmp_path: Path) -> None:
    out = tmp_path / "rt_slow"
    # A 10 ms period so that this 2-core machine keeps up (at 2 ms it is overloaded and every cycle
    # misses anyway, see test_realtime_run_reports_deadlines): the misses here come from the modeled
    # 1000 +- 100 us of compute against the 1000 us deadline. 12 RK4 substeps keep the plant stable.
    over = {**STEP, "trajectory.step_duration_s": 0.3, "run.period_s": 0.01, "plant.substeps": 12,
            "timing.compute_model": "modeled", "timing.dynamics_compute_us": 1000.0,
            "timing.dynamics_jitter_us": 100.0, "controller.miss_policy": "zero",
            # Zero torque in the missed cycles lets joint 3 fall under gravity: no e-stop may end the run early.
            **out_of_reach()}
    rc, s = stack_runner(over, out, mode="realtime")
    assert rc == 0, _diag(out)
    n = 31
    assert s["cycles"] == n
    d = s["deadline"]
    assert d["misses"] > 0 and d["miss_rate"] > 0
    nodes = node_stats(s)
    ctrl = decoded(out)["ctrl"]
    for j in JOINTS:
        st = nodes[j]
        assert st["misses"] > 0
        assert st["miss_policy"] == {"hold": 0, "ijc": 0, "zero": st["misses"]}
        # Each streak of misses is announced on the bus when it starts (EMCY code 1, with the cycle)
        # and reset when it ends (code 0), CANopen style.
        miss_j = trace.load(out / trace.TRACES_FILE)["miss"][:, int(j[-1]) - 1].astype(bool)
        starts = [k for k in range(len(miss_j)) if miss_j[k] and (k == 0 or not miss_j[k - 1])]
        emcy = [sig for _, sig in of(ctrl, f"EMCY_{j.upper()}") if sig["code"] == 1]
        assert [sig["cycle"] for sig in emcy] == starts
    # The coprocessor held every torque frame for the modeled ~1000 us after the last joint state
    # came in (5 sigma of the jitter below it would be 500 us).
    torque = of(ctrl, "TORQUE_CMD")
    assert torque, "the coprocessor completed no cycle"
    for t_torque, sig in torque:
        k = sig["cycle"]
        t_state = max(t for t, name, st in ctrl if name.startswith("JOINT_STATE") and st["cycle"] == k
                      and t <= t_torque)
        assert t_torque - t_state >= 500e-6, (k, t_torque - t_state)
    tr = trace.load(out / trace.TRACES_FILE)
    done = tr["t_done_us"][np.isfinite(tr["t_done_us"])]
    assert done.size and done.min() >= 500.0
    missed = tr["miss"].astype(bool)
    assert np.all(tr["code"][missed] == 0.0)  # the zero policy wrote code 0 for every missed cycle


# -- 6. failures ---------------------------------------------------------------------------------------------

def signal_joint_mid_run(stack_runner, tmp_path: Path, name: str, over: dict, joint: str,
                         sig: signal.Signals) -> tuple[int, Path, dict]:
    """Start a realtime run, send `sig` to one joint controller once cycles are running, wait for the end."""
    out = tmp_path / name
    # Idle pollers on whatever the machine's cpuidle driver (timing.idle_pollers "auto" has them only where
    # there is none): they are looked at mid-run below, and must go with the stack.
    config = stack_runner.config({**STEP, "trajectory.step_duration_s": 6.0, "timing.idle_pollers": True, **over},
                                 out)
    with open(tmp_path / f"{name}.stdout.txt", "w") as log:
        proc = stack_runner.popen(stack_runner.args(config, out, mode="realtime"), stdout=log,
                                  stderr=subprocess.STDOUT)
        try:
            wait_for_syncs(proc, out, 20, time.monotonic() + 120)  # until the run is under way
            # Every row of the process table, by its title (read from /proc: a moment's retry where a
            # loaded machine shows one half-way through its exec of the title).
            want, until = {*NODES, "bus_tap"}, time.monotonic() + 5.0
            while True:
                procs = shell_processes(out)
                roles = {args[1]: pid for pid, args in procs.items() if args[1] != POLLER}
                pollers = {pid: args for pid, args in procs.items() if args[1] == POLLER}
                if (set(roles) == want and len(pollers) == len(os.sched_getaffinity(0))) or time.monotonic() > until:
                    break
                time.sleep(0.1)
            assert set(roles) == want, procs
            # One idle poller per CPU, pinned there, SCHED_IDLE: below every process of the machine.
            assert sorted(int(args[2][3:]) for args in pollers.values()) == sorted(os.sched_getaffinity(0)), pollers
            for pid, args in pollers.items():
                assert os.sched_getscheduler(pid) == os.SCHED_IDLE and os.sched_getaffinity(pid) == {int(args[2][3:])}
            here = os.readlink("/proc/thread-self/ns/net")
            for pid in procs:  # the nodes run in this test's network namespace...
                assert os.readlink(f"/proc/{pid}/ns/net") == here
                if stack_runner.isolated:  # ...a private one: loopback only, no way onto a network
                    rows = Path(f"/proc/{pid}/net/dev").read_text().splitlines()[2:]
                    assert [r.split(":")[0].strip() for r in rows] == ["lo"]
            if joint == "launcher":  # a terminal's Ctrl-C: the signal reaches the whole process group
                os.killpg(proc.pid, sig)
            else:
                os.kill(roles[joint], sig)
            rc = proc.wait(timeout=60)
        finally:
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait()
    assert_no_orphans(out)
    assert (out / "summary.json").is_file(), _diag(out)
    return rc, out, json.loads((out / "summary.json").read_text())


def test_killed_joint_controller_stops_the_stack_cleanly(stack_runner, tmp_path: Path) -> None:
    # SIGKILL joint_3 mid-run in realtime. The coprocessor waits for its state in vain, so the other
    # controllers get no torque: their watchdogs (20 cycles) take them to their safe state and say so
    # (EMCY 2); the supervisor e-stops on that and ends the run; the launcher, which left the dead node
    # to the supervisor first, stops the stack and names the node. A 10 ms period (8 ms deadline) so
    # that this shared 2-core VM keeps its deadlines until the kill.
    # Every other detection is out of reach: the following-error and limit e-stops (the arm drifts without
    # torques), the encoder checks, and the heartbeat timeout (a host stall, or the dead node's silence,
    # must not stop the run before the watchdogs do).
    over = {"run.period_s": 0.01, "plant.substeps": 12, "timing.deadline_us": 8000.0,
            **out_of_reach("watchdog"), "safety.watchdog_cycles": 20}
    rc, out, s = signal_joint_mid_run(stack_runner, tmp_path, "killed", over, "joint_3", signal.SIGKILL)
    assert rc == 1, _diag(out)
    assert s["exit"]["status"] == 1
    assert "joint_3" in s["exit"]["reason"] and s["exit"]["node"] == "joint_3"
    codes = s["exit"]["node_exit_codes"]
    assert codes["joint_3"] == -signal.SIGKILL
    assert all(c is not None for c in codes.values())  # every child was reaped
    # The others reached their safe state, the supervisor stopped the run itself (within the launcher's
    # timeout: it did not have to stop the stack) and they all took its SHUTDOWN.
    assert codes["supervisor"] == 1 and all(codes[n] == 0 for n in NODES - {"joint_3", "supervisor"}), codes
    nodes = node_stats(s)
    last_j3 = int(np.flatnonzero(np.isfinite(trace.load(out / trace.TRACES_FILE)["u"][:, 2]))[-1]) \
        if nodes["joint_3"].get("missing") is None else None
    for j in sorted(set(JOINTS) - {"joint_3"}):
        safe = nodes[j]["safe_state_cycle"]
        assert safe is not None and (last_j3 is None or safe > last_j3), (j, safe, last_j3)
    texts = [e["text"] for e in s["events"]]
    assert any(t.endswith("safe state") and t.startswith("stop: joint_") for t in texts), texts[-10:]
    assert "joint_3 died (exit status -9)" in texts  # the launcher's record
    assert s["complete"] is False and len(s["nodes"]) == 9  # killed: not a complete record
    assert (out / trace.TRACES_FILE).is_file()
    frames = decoded(out)  # the logs are complete, readable frames up to the end
    assert of(frames["ctrl"], "SYNC")


def test_ctrl_c_takes_the_stack_down_and_keeps_the_record(stack_runner, tmp_path: Path) -> None:
    rc, out, s = signal_joint_mid_run(stack_runner, tmp_path, "interrupted", out_of_reach(), "launcher",
                                      signal.SIGINT)
    assert rc == 130, _diag(out)
    assert s["exit"]["reason"] == "interrupted" and s["complete"] is False
    assert not shell_processes(out)  # no orphan
    codes = s["exit"]["node_exit_codes"]
    # Each node was stopped by SIGTERM and wrote its record; the bus tap too, closing its logs.
    assert codes.pop("bus_tap") == 0 and all(c == 143 for c in codes.values()), codes
    tr = trace.load(out / trace.TRACES_FILE)
    ran = int(np.isfinite(tr["u"]).any(axis=1).sum())
    assert 20 <= ran < tr["q_d"].shape[0]  # what ran before Ctrl-C is kept
    syncs = [sig["cycle"] for _, sig in of(decoded(out)["ctrl"], "SYNC")]
    assert syncs == list(range(len(syncs))) and len(syncs) >= ran


def test_hung_joint_controller_faults_the_run(stack_runner, tmp_path: Path) -> None:
    # SIGSTOP: the process lives but goes silent. The supervisor notices the missing heartbeats,
    # stops the run as FAULT and exits 1; the launcher escalates SIGTERM -> SIGKILL on the hung node.
    # Every other detection is set out of reach: the other controllers' watchdogs (no torque without
    # joint_2's state), the following-error and joint-limit e-stops (the arm drifts meanwhile: a limit
    # e-stop once came first, at cycle 728, in a fresh-clone CI run) and the encoder checks. This test
    # is about the heartbeat.
    rc, out, s = signal_joint_mid_run(stack_runner, tmp_path, "hung", {
        **out_of_reach("heartbeat"), "timing.heartbeat_timeout_s": 1.5}, "joint_2", signal.SIGSTOP)
    assert rc == 1, _diag(out)
    assert "fault" in s["exit"]["reason"]
    pollers = s["idle_poll"]["pollers"]  # they spun from START to the run's end, and then went
    assert pollers["cpus"] == sorted(os.sched_getaffinity(0)) and pollers["cpu_s"] > 0 and pollers["why"] is None
    faults = [e["text"] for e in s["events"] if e["kind"] == "fault"]
    assert faults and faults[0].startswith("joint_2: heartbeat lost"), s["events"][-12:]
    codes = s["exit"]["node_exit_codes"]
    assert codes["joint_2"] == -signal.SIGKILL
    assert codes["supervisor"] == 1
    assert all(codes[n] == 0 for n in NODES - {"joint_2", "supervisor"}), codes  # they got the SHUTDOWN
    assert of(decoded(out)["ctrl"], "RUN_CONTROL")[-1][1]["command"] == 4


def test_failed_start_exits_3_and_leaves_nothing(stack_runner, tmp_path: Path) -> None:
    # The plant hangs (SIGSTOP) as soon as it is forked, before it opens a bus (HIL_STOP_AT_BOOT): no
    # joint controller ever reads an encoder, so none reports READY and the supervisor gives up after
    # start_timeout_s.
    out = tmp_path / "nostart"
    config = stack_runner.config({**STEP, "trajectory.step_duration_s": 0.2, "timing.start_timeout_s": 2.0}, out)
    with open(tmp_path / "nostart.stdout.txt", "w") as log:
        proc = stack_runner.popen(stack_runner.args(config, out), stdout=log, stderr=subprocess.STDOUT,
                                  env={**os.environ, "HIL_STOP_AT_BOOT": "plant"})
        try:
            rc = proc.wait(timeout=90)
        finally:
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait()
    frames = decoded(out)
    assert not [n for _, n, _ in frames["wiring"] if n.startswith("ENCODER")], "the plant got going before SIGSTOP"
    assert rc == 3, _diag(out)
    assert_no_orphans(out)
    s = json.loads((out / "summary.json").read_text())
    assert s["exit"]["status"] == 3 and "did not start" in s["exit"]["reason"]
    codes = s["exit"]["node_exit_codes"]
    assert codes["supervisor"] == 3 and codes["plant"] == -signal.SIGKILL  # SIGTERM cannot reach a stopped process
    assert all(c is not None for c in codes.values())
    assert "not ready after 2 s" in (out / "logs" / "supervisor.log").read_text()
    assert not of(frames["ctrl"], "SYNC")  # no cycle ran


# -- 7. bad input ----------------------------------------------------------------------------------------------

@pytest.mark.parametrize(
    ("toml", "key"),
    [
        ('[run]\nscheme = "CT3"\nbogus = 1\n', "run.bogus"),
        ("[bus.ctrl]\nport = 46000\nchannel = \"vcan0\"\nfd = true\nspeed = 5\n", "bus.ctrl.speed"),
        ("[timing]\ndeadline_us = -5.0\n", "timing.deadline_us"),
        # Found only once the arm is loaded, which `hil run` does before it starts anything.
        ('[arm]\ndrive = "no_such_drive.toml"\n', "arm.drive"),
        ("[controller]\nkp = [1.0, 2.0]\n", "controller.kp"),
    ],
    ids=["unknown-key", "unknown-nested-key", "out-of-range", "missing-drive", "per-joint-length"],
)
def test_bad_config_exits_2_naming_the_key(stack_runner, tmp_path: Path, toml: str, key: str) -> None:
    cfg = tmp_path / "bad.toml"
    cfg.write_text(toml)
    out = tmp_path / "never"
    done = stack_runner.cli(["run", str(cfg), "--out", str(out)], timeout=60)
    assert done.returncode == 2
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and key in lines[0], done.stderr
    assert not out.exists()  # nothing started: the launcher makes the run folder first
    assert_no_orphans(out)


def test_encoder_noise_keeps_lockstep_equal_to_the_reference(stack_runner, tmp_path: Path) -> None:
    # The noise is a function of (seed, cycle, joint), not of how often the plant published its
    # encoders while it waited for START (the stack and the reference do that a different number of times).
    out = tmp_path / "noise"
    rc, _ = stack_runner({**STEP, "trajectory.step_duration_s": 0.2, "plant.encoder_noise_counts": 2.0,
                          "run.seed": 5}, out)
    assert rc == 0, _diag(out)
    got = assert_equals_reference(out)
    q = got["enc_true"][:20, 1]  # joint 2 is held at 0 (locked): its counts are the noise alone
    assert len(set(q.tolist())) > 2


def test_a_babbling_node_in_lockstep_equals_the_reference(stack_runner, tmp_path: Path) -> None:
    # The CAN timing model is part of the coprocessor's virtual timeline: under a babbling node the
    # stack misses the deadlines the reference misses, its joint controllers' watchdogs latch their
    # safe state in the same cycle, and the supervisor stops the run where the reference does.
    out = tmp_path / "babble"
    babble = [{"kind": "babble", "node": "joint_3", "at_cycle": 30, "cycles": 20, "every_us": 100.0}]
    rc, s = stack_runner({**STEP, "trajectory.step_duration_s": 0.2, "faults": babble,
                          "safety.watchdog_cycles": 5}, out)
    assert rc == 1 and s["exit"]["status"] == 1 and "fault" in s["exit"]["reason"], _diag(out)
    got = assert_equals_reference(out)
    assert np.flatnonzero(got["miss"].any(axis=1)).tolist() == list(range(30, 35))
    assert np.flatnonzero(got["safe"].all(axis=1)).tolist() == [34, 35]  # latched at 34; 35 ran to its end
    (rec,) = s["faults"]
    assert rec["detected_cycle"] == 30 and rec["detection_latency_cycles"] == 0
    assert rec["safe_state_cycle"] == {f"joint_{j}": 34 for j in range(1, 7)} and rec["stopped_at_cycle"] == 35
    ctrl = decoded(out)["ctrl"]
    emcy = [sig for _, sig in of(ctrl, "EMCY_JOINT_1")]
    assert [(sig["code"], sig["cycle"]) for sig in emcy] == [(1, 30), (2, 34)]  # miss streak, then safe state
    assert of(ctrl, "RUN_CONTROL")[-2][1]["command"] == 3  # STOP, then SHUTDOWN


def test_open_loop_stepped_sine_in_lockstep_equals_the_reference(stack_runner, tmp_path: Path) -> None:
    # The identification's excitation (hil.experiments.identify): IJC3 with kp = 0 on joint 5, the others
    # locked, the torque command J qdd_d of the trajectory "sines"; with the gain sweep's kv turned up during
    # the run (hil.experiments.gains: controller.kv_doubling_s).
    out = tmp_path / "sines"
    over = {"run.trajectory": "sines", "run.scheme": "IJC3", "run.seed": 3, "trajectory.excite_joint": 5,
            "trajectory.excite_hz": [10.0, 5.0], "trajectory.excite_periods": [1, 1],
            "trajectory.excite_velocity_rad_s": 0.3, "controller.kp": [0.0] * 6, "controller.kv": [2.0] * 6,
            "controller.kv_doubling_s": 0.1}
    rc, s = stack_runner(over, out)
    assert rc == 0, _diag(out)
    assert s["trajectory"] == "sines" and s["cycles"] == 201  # 0.1 s fade-in, 0.1 s at 10 Hz, 0.2 s at 5 Hz, the end
    got = assert_equals_reference(out)
    assert np.all(got["q_true"][:, [0, 1, 2, 3, 5]] == 0.0)  # locked
    assert np.max(np.abs(got["q_true"][:, 4])) > 1e-3


def test_t1_played_fast_saturates_and_e_stops_like_the_reference(stack_runner, tmp_path: Path) -> None:
    # hil experiment saturation's fastest case, with a DAC delay of its own: T1 at 5x under CT3 clips the
    # amplifiers, joint 2's following error passes 1 rad and the supervisor stops the run in the cycle
    # the reference stops it.
    out = tmp_path / "fast"
    rc, s = stack_runner({"trajectory.time_scale": 5.0, "timing.dac_latch": "fixed", "plant.dac_delay_s": 0.0005},
                         out, scheme="CT3", trajectory="T1")
    assert rc == 1 and s["exit"]["status"] == 1, _diag(out)
    got = assert_equals_reference(out)
    (stop,) = [e for e in s["events"] if e["kind"] == "fault"]
    assert stop["text"].startswith("joint_2: following error") and stop["cycle"] == 119
    assert (np.abs(got["tau_cmd"][:119, 1]) == 80.0).sum() > 20  # joint 2's current limit
