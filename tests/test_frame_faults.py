"""Frame faults (drop, delay, duplicate, reorder, corrupt): one lockstep stack run per kind, seeded.

Each asserts that the fault happened (the bus log, the record), that it was detected and with what
latency in cycles, the receivers' reaction, that the stack equals `hil simulate` under it, and that
nothing recorded was lost (traces complete to the stop, the bus log read back frame by frame). The rest
are `hil simulate` runs (the same nodes, the reference engine) and config errors.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from conftest import out_of_reach
from conftest import run_diagnostics as _diag

from hil.bus.codec import Codec, FrameError
from hil.bus.frame_faults import FramePlan
from hil.bus.log import read_log
from hil.cli import main
from hil.config import load_config, parse_config
from hil.sim import trace
from hil.sim.reference import simulate

CODEC = Codec()
STEP = {"run.trajectory": "step", "trajectory.step_duration_s": 0.2}  # 101 cycles
N = 101
LOST, INVALID, STALE = 1, 2, 4
EMCY_DEADLINE, EMCY_SAFE, EMCY_BAD = 1, 2, 3


# -- helpers ------------------------------------------------------------------------------------------------

def _config(faults: list[dict], **over: object):
    base = load_config()
    raw = base.model_dump(mode="python")
    raw["base_dir"] = base.base_dir
    raw["run"]["trajectory"] = "step"
    raw["trajectory"]["step_duration_s"] = 0.2
    raw["faults"] = faults
    for key, v in over.items():
        sec, name = key.split(".")
        raw[sec][name] = v
    return parse_config(raw)


def bus_log(out: Path) -> tuple[list[tuple[str, dict]], int]:
    """The control bus log read back: every frame decoded (name, signals), and how many failed the DBC's
    checks (a corrupted payload: the E2E CRC or a range)."""
    rows, bad = [], 0
    for msg in read_log(out / "ctrl.log"):
        try:
            rows.append(CODEC.decode(msg))
        except FrameError as exc:
            assert "CRC mismatch" in str(exc) or "outside" in str(exc), exc
            bad += 1
    return rows, bad


def run_and_check(stack_runner, out: Path, faults: list[dict], rc_want: int = 0, **over: object) -> tuple:
    """The stack under `faults`: its exit status, summary, traces (equal to the reference's), the control
    bus log read back and its count of corrupted frames."""
    rc, s = stack_runner({**STEP, "faults": faults, **over}, out)
    assert rc == rc_want and s is not None, _diag(out)
    cfg = load_config(out / "config.json")
    ref = simulate(cfg)
    got = trace.load(out / trace.TRACES_FILE)
    for key in sorted(set(ref.arrays) & set(got)):
        assert np.array_equal(got[key], ref.arrays[key], equal_nan=True), f"{key}: the stack differs from the reference"
    assert {"torque_rx", "state_rx", "miss", "code", "q_true"} <= set(got)
    assert s["faults"] == json.loads(json.dumps(ref.summary()["faults"]))  # the same record
    # Nothing recorded was lost: every cycle that ran has its traces, up to the stop.
    ran = s["deadline"]["cycles_run"]
    assert np.isfinite(got["u"][:ran]).all() and np.isfinite(got["code"][:ran]).all()
    assert np.isfinite(got["q_true"][:ran + 1]).all()
    rows, bad = bus_log(out)
    syncs = [sig["cycle"] for name, sig in rows if name == "SYNC"]
    assert syncs == list(range(ran)), "a SYNC per cycle run, in order"
    return s, got, rows, bad


def torque_cycles(rows: list[tuple[str, dict]]) -> list[int]:
    return [sig["cycle"] for name, sig in rows if name == "TORQUE_CMD"]


def emcy(rows: list[tuple[str, dict]], code: int) -> list[tuple[str, int, int]]:
    return [(name, sig["cycle"], sig["joint"]) for name, sig in rows
            if name.startswith("EMCY_") and sig["code"] == code]


# -- one lockstep stack run per kind ---------------------------------------------------------------------------

def test_drop_bursts_of_torques_are_misses_at_once(stack_runner, tmp_path: Path) -> None:
    fault = {"kind": "drop", "frames": ["TORQUE_CMD"], "at_cycle": 30, "cycles": 30, "probability": 0.2,
             "burst": 3}
    s, tr, rows, bad = run_and_check(stack_runner, tmp_path / "drop", [fault], **{"run.seed": 3})
    dropped = [k for name, k in FramePlan(_config([fault], **{"run.seed": 3}), CODEC, N).acts[0]]
    assert dropped and len(dropped) < 30 and all(30 <= k < 62 for k in dropped)
    # It happened: those torques are not on the bus, every other one is, once.
    assert torque_cycles(rows) == [k for k in range(N) if k not in dropped] and bad == 0
    # Detected in the very cycle (its virtual deadline passed), by all six joint controllers...
    rx = tr["torque_rx"]
    assert np.flatnonzero(rx.any(axis=1)).tolist() == dropped and np.all(rx[dropped] == LOST)
    (rec,) = s["faults"]
    assert rec["dropped"] == len(dropped) and rec["injected_cycle"] == dropped[0]
    assert rec["detected_cycle"] == dropped[0] and rec["detection_latency_cycles"] == 0
    assert rec["detected_by"].startswith("joint controllers")
    # ...which applied the miss policy ('hold': the last code) and said so at each streak's start.
    assert np.flatnonzero(tr["miss"].any(axis=1)).tolist() == dropped and rec["misses"] == len(dropped)
    for k in dropped:
        assert np.array_equal(tr["code"][k], tr["code"][k - 1])
    starts = [k for k in dropped if k - 1 not in dropped]
    assert sorted({c for _, c, _ in emcy(rows, EMCY_DEADLINE)}) == starts
    assert len(emcy(rows, EMCY_DEADLINE)) == 6 * len(starts)


def test_a_delayed_joint_state_pushes_the_torques_past_the_deadline(stack_runner, tmp_path: Path) -> None:
    # On the CAN timing model: joint 6's state queued 300 us + up to 600 us late (seeded), in half of the
    # cycles 40..59; the torques wait for it, and those past 1000 us are misses.
    fault = {"kind": "delay", "frames": ["JOINT_STATE_J6"], "at_cycle": 40, "cycles": 20, "delay_us": 300.0,
             "jitter_us": 600.0, "probability": 0.5}
    s, tr, rows, bad = run_and_check(stack_runner, tmp_path / "delay", [fault], **{"run.seed": 11})
    base = simulate(_config([], **{"run.seed": 11}))
    t_done, t0 = tr["t_done_us"], base["t_done_us"]
    delayed = [k for _, k in FramePlan(_config([fault], **{"run.seed": 11}), CODEC, N).acts[0]]
    assert 0 < len(delayed) < 20
    late = [k for k in range(N) if t_done[k] > t0[k]]
    assert late and set(late) <= set(delayed)  # later where the delay outlasts the others' queueing
    missed = np.flatnonzero(tr["miss"].any(axis=1)).tolist()
    assert missed == [k for k in delayed if t_done[k] > 1000.0] and missed and len(missed) < len(delayed)
    (rec,) = s["faults"]
    assert rec["delayed"] == len(delayed) and rec["misses"] == len(missed)
    assert rec["detected_cycle"] == missed[0] and rec["detection_latency_cycles"] == missed[0] - delayed[0]
    assert torque_cycles(rows) == list(range(N)) and bad == 0  # nothing lost, only late
    assert [sig["t_done_us"] for name, sig in rows if name == "TORQUE_CMD"] == np.round(t_done).tolist()


def test_duplicates_are_discarded_by_the_counter_check(stack_runner, tmp_path: Path) -> None:
    fault = {"kind": "duplicate", "frames": ["TORQUE_CMD", "JOINT_STATE_J1"], "at_cycle": 20, "cycles": 5,
             "copies": 2}
    s, tr, rows, bad = run_and_check(stack_runner, tmp_path / "dup", [fault])
    cycles = torque_cycles(rows)
    assert [cycles.count(k) for k in range(N)] == [3 if 20 <= k < 25 else 1 for k in range(N)]
    states = [sig["cycle"] for name, sig in rows if name == "JOINT_STATE_J1"]
    assert [states.count(k) for k in range(N)] == [3 if 20 <= k < 25 else 1 for k in range(N)]
    # Detected in each cycle, by every receiver's counter check, and harmless: the run is the fault-free one.
    assert np.flatnonzero(tr["torque_rx"].any(axis=1)).tolist() == list(range(20, 25))
    assert np.all(tr["torque_rx"][20:25] == STALE)
    assert np.flatnonzero(tr["state_rx"][:, 0]).tolist() == list(range(20, 25))
    clean = simulate(_config([]))
    for key in ("q_true", "code", "u", "t_done_us"):
        assert np.array_equal(tr[key], clean[key], equal_nan=True), key
    (rec,) = s["faults"]
    assert rec["duplicated"] == 10 and rec["detected_cycle"] == 20 and rec["detection_latency_cycles"] == 0
    assert rec["misses"] == 0 and bad == 0 and rec["discarded"] == 5 * 6 + 5 and "counter check" in rec["reaction"]


def test_a_reordered_torque_is_late_for_its_cycle(stack_runner, tmp_path: Path) -> None:
    # TORQUE_CMD of cycle 40 goes out behind that of 41: for cycle 40 it is missing (the miss policy);
    # when it comes, its counter is older than the last one seen: discarded.
    fault = {"kind": "reorder", "frames": ["TORQUE_CMD"], "at_cycle": 40, "cycles": 1}
    s, tr, rows, bad = run_and_check(stack_runner, tmp_path / "reorder", [fault])
    assert torque_cycles(rows) == [*range(40), 41, 40, *range(42, N)] and bad == 0
    assert np.flatnonzero(tr["miss"].any(axis=1)).tolist() == [40]
    assert np.all(tr["torque_rx"][40] == LOST | STALE) and not tr["torque_rx"][41:].any()
    (rec,) = s["faults"]
    assert rec["reordered"] == 1 and rec["detected_cycle"] == 40 and rec["detection_latency_cycles"] == 0
    assert rec["detected_by"].startswith("joint controllers: no torque")
    assert sorted(c for _, c, _ in emcy(rows, EMCY_DEADLINE)) == [40] * 6


def test_a_corrupted_payload_is_caught_by_the_crc_and_reported(stack_runner, tmp_path: Path) -> None:
    # A faulty coprocessor and joint 2: 2 bits flipped in their frames of cycles 60..62, after the
    # software sealed them: the CAN CRC is fine, the E2E CRC is not.
    fault = {"kind": "corrupt", "frames": ["JOINT_STATE_J2", "TORQUE_CMD"], "at_cycle": 60, "cycles": 3,
             "bits": 2}
    s, tr, rows, bad = run_and_check(stack_runner, tmp_path / "corrupt", [fault])
    assert bad == 6  # on the wire, and failing the DBC's checks when read back
    assert torque_cycles(rows) == [k for k in range(N) if not 60 <= k <= 62]
    # The coprocessor computed cycles 60..62 with joint 2's last good state, and said so (EMCY 3, joint 2);
    # every joint controller caught the torques (EMCY 3) and applied its miss policy.
    assert np.flatnonzero(tr["state_rx"][:, 1]).tolist() == [60, 61, 62] and not tr["state_rx"][:, 2:].any()
    assert emcy(rows, EMCY_BAD).count(("EMCY_DYNAMICS", 60, 2)) == 1
    assert sorted(c for n, c, _ in emcy(rows, EMCY_BAD) if n.startswith("EMCY_JOINT")) == [60] * 6 + [61] * 6 + [62] * 6
    assert np.all(tr["torque_rx"][60:63] == INVALID) and np.flatnonzero(tr["miss"].any(axis=1)).tolist() == [60, 61, 62]
    (rec,) = s["faults"]
    assert rec["corrupted"] == 6 and rec["layer"] == "payload" and rec["stale_states"] == 3 and rec["misses"] == 3
    assert rec["reaction"] == ("joint controllers: miss policy 'hold' in 3 cycles; "
                               "coprocessor: 3 joint states replaced by the last good one")
    assert rec["detected_cycle"] == 60 and rec["detection_latency_cycles"] == 0
    texts = [e["text"] for e in s["events"] if e["kind"] == "emcy" and e["code"] == EMCY_BAD]
    assert len(texts) == 21 and "dynamics: bad frame (E2E CRC or range check failed)" in texts
    nodes = {n["name"]: n for n in s["nodes"]}
    assert nodes["dynamics"]["bad_frames"] == 3 and all(nodes[f"joint_{j}"]["bad_frames"] == 3 for j in range(1, 7))


def test_torques_lost_past_the_watchdog_stop_the_run(stack_runner, tmp_path: Path) -> None:
    # A CAN CRC error on every TORQUE_CMD from cycle 50 (never delivered: a drop); after 5 cycles without a
    # valid torque the joint controllers latch their safe state and the supervisor e-stops.
    fault = {"kind": "corrupt", "layer": "crc", "frames": ["TORQUE_CMD"], "at_cycle": 50}
    s, _, rows, bad = run_and_check(stack_runner, tmp_path / "crc", [fault], rc_want=1,
                                     **{"safety.watchdog_cycles": 5})
    assert s["exit"]["status"] == 1 and "fault" in s["exit"]["reason"]
    (rec,) = s["faults"]
    assert rec["detected_cycle"] == 50 and rec["detection_latency_cycles"] == 0
    assert rec["safe_state_cycle"] == {f"joint_{j}": 54 for j in range(1, 7)} and rec["stopped_at_cycle"] == 55
    assert rec["corrupted"] == 6  # cycles 50..55 ran
    assert torque_cycles(rows) == list(range(50)) and bad == 0
    assert sorted({c for _, c, _ in emcy(rows, EMCY_SAFE)}) == [54]
    assert s["deadline"]["cycles_run"] == 56


def test_setpoints_missing_late_or_corrupted_hold_the_last_one(stack_runner, tmp_path: Path) -> None:
    # The supervisor's setpoints: joint 2's lost in cycles 30-33, all six corrupted in 50-51, joint 1's of
    # cycle 70 behind that of 71, joint 3's of 80-81 sent 900 us late (past its cycle's SYNC, 800 us after).
    faults = [{"kind": "drop", "frames": ["SETPOINT_J2"], "at_cycle": 30, "cycles": 4},
              {"kind": "corrupt", "node": "supervisor", "at_cycle": 50, "cycles": 2},
              {"kind": "reorder", "frames": ["SETPOINT_J1"], "at_cycle": 70, "cycles": 1},
              {"kind": "delay", "frames": ["SETPOINT_J3"], "at_cycle": 80, "cycles": 2, "delay_us": 900.0}]
    s, tr, rows, bad = run_and_check(stack_runner, tmp_path / "setpoints", faults)
    assert bad == 12
    sp = {j: [sig["cycle"] for name, sig in rows if name == f"SETPOINT_J{j}"] for j in (1, 2, 3)}
    assert sp[2] == [k for k in range(N) if not (30 <= k <= 33 or 50 <= k <= 51)]
    assert sp[1] == [k for k in range(70) if k not in (50, 51)] + [71, 70, *range(72, N)]
    assert sp[3] == [k for k in range(N) if k not in (50, 51, 80, 81)]  # lockstep: lost for its cycle
    rx = tr["setpoint_rx"]
    assert np.argwhere(rx[:, 1] == LOST).ravel().tolist() == [30, 31, 32, 33]
    assert np.all(rx[50:52] == INVALID) and rx[70, 0] == LOST | STALE and rx[80:82, 2].tolist() == [LOST, LOST]
    assert sorted(c for n, c, _ in emcy(rows, EMCY_BAD)) == [50] * 6 + [51] * 6
    recs = s["faults"]
    assert [r["detected_cycle"] for r in recs] == [30, 50, 70, 80]
    assert all(r["detection_latency_cycles"] == 0 for r in recs)
    assert [r["stale_setpoints"] for r in recs] == [4, 12, 1, 2]
    assert not tr["miss"].any()  # the torques were on time throughout


# -- the reference: the plan's determinism and what it means ---------------------------------------------------

def test_the_plan_is_a_function_of_the_seed() -> None:
    fault = [{"kind": "drop", "frames": ["TORQUE_CMD"], "probability": 0.1, "burst": 2}]
    a = FramePlan(_config(fault), CODEC, N).acts[0]
    assert a == FramePlan(_config(fault), CODEC, N).acts[0]
    assert a != FramePlan(_config(fault, **{"run.seed": 2}), CODEC, N).acts[0]


def test_a_crc_error_is_a_drop() -> None:
    frames = {"frames": ["TORQUE_CMD", "JOINT_STATE_J3"], "at_cycle": 30, "cycles": 4}
    crc = simulate(_config([{"kind": "corrupt", "layer": "crc", **frames}]))
    drop = simulate(_config([{"kind": "drop", **frames}]))
    for key in crc.arrays:
        assert np.array_equal(crc[key], drop[key], equal_nan=True), key


def test_a_node_names_the_frames_it_sends() -> None:
    tr = simulate(_config([{"kind": "drop", "node": "joint_4", "at_cycle": 30, "cycles": 2}]))
    assert np.argwhere(tr["state_rx"]).tolist() == [[30, 3], [31, 3]]  # JOINT_STATE_J4, stale
    assert not tr["miss"].any()  # the coprocessor computed with joint 4's last state, in time


def test_every_single_bit_flip_of_a_torque_is_caught() -> None:
    f = CODEC.frame("TORQUE_CMD")(cycle=7, t_done_us=500, tau_code_1=1, tau_code_2=-2, tau_code_3=3,
                                  tau_code_4=-4, tau_code_5=5, tau_code_6=-6)
    data = CODEC.pack(f)
    assert CODEC.unpack(0x030, data)[:-1] == f[:-1]
    for bit in range(8 * 18):  # every bit that carries a signal, the CRC's own included
        flipped = bytearray(data)
        flipped[bit // 8] ^= 1 << (bit % 8)
        with pytest.raises(FrameError, match="CRC mismatch"):
            CODEC.unpack(0x030, bytes(flipped))


# -- bad configs ---------------------------------------------------------------------------------------------------

@pytest.mark.parametrize(
    ("fault", "key"),
    [
        ('kind = "drop"\nframes = ["NO_SUCH_FRAME"]', "faults.0.frames"),
        ('kind = "corrupt"\nframes = ["SYNC"]', "faults.0.frames"),
        ('kind = "drop"\nframes = ["SETPOINT_J1"]\nnode = "dynamics"', "faults.0.node"),
        ('kind = "duplicate"\nnode = "joint_9"', "faults.0.node"),
        ('kind = "reorder"\nnode = "plant"', "faults.0.node"),
        ('kind = "drop"\nprobability = 1.5\nframes = ["TORQUE_CMD"]', "faults.0.drop.probability"),
        ('kind = "delay"\nframes = ["TORQUE_CMD"]\ndelay_us = -1.0', "faults.0.delay.delay_us"),
        ('kind = "drop"\nframes = ["TORQUE_CMD"]\nat_s = -0.5', "faults.0.drop.at_s"),
        ('kind = "drop"\nframes = ["TORQUE_CMD"]\nburst = 0', "faults.0.drop.burst"),
        ('kind = "corrupt"\nframes = ["TORQUE_CMD"]\nlayer = "bits"', "faults.0.corrupt.layer"),
        ('kind = "drop"', "faults.0.drop.frames"),
    ],
    ids=["unknown-frame", "not-a-target", "not-that-nodes", "unknown-node", "node-sends-none", "probability-above-1",
         "negative-delay", "negative-time", "zero-burst", "unknown-layer", "no-target"],
)
def test_bad_frame_fault_configs_exit_2_naming_the_key(tmp_path: Path, capsys: pytest.CaptureFixture,
                                                       fault: str, key: str) -> None:
    p = tmp_path / "bad.toml"
    p.write_text(f'[run]\ntrajectory = "step"\n[[faults]]\n{fault}\n')
    assert main(["simulate", str(p), "--out", str(tmp_path / "never")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and key in err[0], err
    assert not (tmp_path / "never" / "summary.json").exists()


def test_hil_run_refuses_an_unknown_frame_name(stack_runner, tmp_path: Path) -> None:
    p = tmp_path / "bad.toml"
    p.write_text('[[faults]]\nkind = "drop"\nframes = ["TORQUE_CMND"]\n')
    done = stack_runner.cli(["run", str(p), "--out", str(tmp_path / "never")], timeout=60)
    lines = done.stderr.strip().splitlines()
    assert done.returncode == 2 and len(lines) == 1 and "faults.0.frames" in lines[0] and "TORQUE_CMND" in lines[0]
    assert not (tmp_path / "never").exists()


# -- realtime: the sender's shell, on the wall clock ------------------------------------------------------------

def test_the_realtime_sender_drops_delays_duplicates_reorders_and_corrupts() -> None:
    """`FrameFaults.send` as a realtime shell calls it, with a writer that records what reaches the bus."""
    from hil.bus.frame_faults import FrameFaults

    faults = [
        {"kind": "drop", "frames": ["TORQUE_CMD"], "at_cycle": 1, "cycles": 1},
        {"kind": "delay", "frames": ["TORQUE_CMD"], "at_cycle": 2, "cycles": 1, "delay_us": 400.0},
        {"kind": "duplicate", "frames": ["TORQUE_CMD"], "at_cycle": 3, "cycles": 1, "copies": 2},
        {"kind": "reorder", "frames": ["TORQUE_CMD"], "at_cycle": 4, "cycles": 1},
        {"kind": "corrupt", "frames": ["TORQUE_CMD"], "at_cycle": 6, "cycles": 1, "bits": 3},
    ]
    ff = FrameFaults(FramePlan(_config(faults, **{"run.mode": "realtime"}), CODEC, N))
    wire: list[tuple[float, bytes]] = []
    clock = [0.0]

    def write(can_id: int, data: bytes, fd: bool, brs: bool) -> None:
        wire.append((clock[0], data))

    Torque = CODEC.frame("TORQUE_CMD")
    for k in range(8):
        clock[0] = k * 0.002
        f = Torque(cycle=k, t_done_us=500, tau_code_1=k, tau_code_2=0, tau_code_3=0, tau_code_4=0,
                   tau_code_5=0, tau_code_6=0)
        ff.send(f, f.ID, CODEC.pack(f), True, True, [write], realtime=True, now=clock[0])
        if ff.due <= clock[0] + 0.001:  # the shell's loop: the held frame when its time has come
            clock[0] = ff.due
            ff.flush(clock[0])
    got = []
    for t, data in wire:
        try:
            got.append((round(t * 1e6), CODEC.unpack(0x030, data).cycle))
        except FrameError:
            got.append((round(t * 1e6), "bad"))
    assert got == [(0, 0), (4400, 2), (6000, 3), (6000, 3), (6000, 3), (10000, 5), (10000, 4), (12000, "bad"),
                   (14000, 7)]  # 1 dropped; 2 400 us late; 3 thrice; 4 behind 5; 6 corrupted
    assert ff.done == {"dropped": 1, "delayed": 1, "duplicated": 2, "reordered": 1, "corrupted": 1}


def test_realtime_torques_corrupted_and_dropped(stack_runner, tmp_path: Path) -> None:
    # A 10 ms period so that this shared machine keeps up (tests/test_stack.py): the misses here are the
    # faults'. Cycles 10-12: every torque corrupted (caught: EMCY 3, the miss policy at once); 20-22:
    # not sent at all (the joint controllers' deadline timers: the miss policy).
    out = tmp_path / "rt"
    faults = [{"kind": "corrupt", "frames": ["TORQUE_CMD"], "at_cycle": 10, "cycles": 3},
              {"kind": "drop", "frames": ["TORQUE_CMD"], "at_cycle": 20, "cycles": 3}]
    rc, s = stack_runner({**STEP, "trajectory.step_duration_s": 0.4, "run.period_s": 0.01, "plant.substeps": 12,
                          **out_of_reach(), "faults": faults}, out, mode="realtime")
    assert rc == 0 and s is not None, _diag(out)
    rows, bad = bus_log(out)
    assert bad == 3
    torques = torque_cycles(rows)
    assert not {10, 11, 12, 20, 21, 22} & set(torques) and {9, 13, 19, 23} <= set(torques)
    # Each joint controller reports each bad torque (of the cycle it computed last: the payload's own
    # cycle cannot be trusted; a frame come past its deadline may find a later cycle computed, as many
    # cycles later as a host stall lasts, but not past the next torque it takes).
    bad_torques = [c for n, c, _ in emcy(rows, EMCY_BAD) if n.startswith("EMCY_JOINT")]
    assert len(bad_torques) == 18 and set(bad_torques) <= set(range(10, 20)), bad_torques
    tr = trace.load(out / trace.TRACES_FILE)
    assert tr["miss"][10:13].all() and tr["miss"][20:23].all()
    assert ((tr["torque_rx"][10:13] & (LOST | INVALID)) != 0).all()  # none taken: bad, or (late) lost
    recs = {r["kind"]: r for r in s["faults"]}
    assert recs["corrupt"]["detected_cycle"] == 10 and recs["corrupt"]["detection_latency_cycles"] == 0
    assert recs["drop"]["dropped"] == 3 and recs["drop"]["detected_cycle"] == 20
    assert recs["drop"]["detected_by"].startswith("joint controllers")
    nodes = {n["name"]: n for n in s["nodes"]}
    assert nodes["dynamics"]["frame_faults"] == {"dropped": 3, "delayed": 0, "duplicated": 0, "reordered": 0,
                                                 "corrupted": 3}


@pytest.mark.parametrize(
    ("example", "rc_want", "want"),
    [
        ("torque_drops.toml", 0, {"dropped": 43, "injected_cycle": 526, "detected_cycle": 526, "misses": 43,
                                  "safe_state_cycle": None, "stopped_at_cycle": None}),
        ("corrupt_torques.toml", 1, {"corrupted": 101, "injected_cycle": 500, "detected_cycle": 500, "misses": 100,
                                     "safe_state_cycle": {f"joint_{j}": 599 for j in range(1, 7)},
                                     "stopped_at_cycle": 600}),
    ],
)
def test_the_examples_do_what_docs_faults_md_says(stack_runner, tmp_path: Path, example: str, rc_want: int,
                                                  want: dict) -> None:
    cfg = load_config(Path(__file__).parents[1] / "configs" / "faults" / example)  # the default run and its fault
    out = tmp_path / example.removesuffix(".toml")
    s, _, _, _ = run_and_check(stack_runner, out, [f.model_dump(mode="json") for f in cfg.faults], rc_want,
                               **{"run.trajectory": "T1"})
    (rec,) = s["faults"]
    assert {k: rec[k] for k in want} == want
    assert rec["detection_latency_cycles"] == 0
