"""The CAN timing model of lockstep's virtual timeline, and the bus faults that act on it.

The hand-computed case: classic CAN at 1 Mbit/s, 11-bit ids, worst-case stuffing with the 3-bit
interframe space, bits = 8n + 47 + floor((34 + 8n - 1) / 4) (Davis et al. 2007, eq. 3): an 8-byte
frame is 64 + 47 + 24 = 135 bits = 135 us, a 2-byte frame 16 + 47 + 12 = 75 us.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from hil.bus.codec import default_codec
from hil.bus.load import frame_bits
from hil.bus.timeline import Request, arbitrate
from hil.cli import main
from hil.config import load_config, parse_config
from hil.faults.timing import timeline_faults
from hil.sim.reference import simulate

T8, T2 = 135.0, 75.0


def test_frame_lengths_of_the_hand_computed_case() -> None:
    assert frame_bits(8, False) == (135, 0) and frame_bits(2, False) == (75, 0)


def test_arbitration_lowest_id_wins_and_no_frame_is_preempted() -> None:
    reqs = [
        Request(0.0, 0x300, T8, "a"),  # alone on the idle bus: 0 .. 135
        Request(10.0, 0x200, T8, "b"),  # queued while a is on the wire
        Request(20.0, 0x100, T2, "c"),  # queued later, but the lowest id: wins the idle bus at 135
        Request(500.0, 0x050, T2, "d"),  # the bus is idle again by then: 500 .. 575
        Request(500.0, 0x040, T2, "e"),  # ready at the same time with a lower id: first, 500 .. 575
    ]
    done = arbitrate(reqs)
    assert done[0] == T8  # a: 135
    assert done[2] == T8 + T2  # c: 135 .. 210
    assert done[1] == T8 + T2 + T8  # b: 210 .. 345
    assert done[4] == 500.0 + T2  # e: 500 .. 575
    assert done[3] == 500.0 + 2 * T2  # d: 575 .. 650


def test_a_frame_waits_for_the_bus_to_go_idle() -> None:
    # The higher-priority frame comes 1 us after a low one took the bus: it waits the whole frame.
    done = arbitrate([Request(0.0, 0x7FF, T8), Request(1.0, 0x001, T2)])
    assert done == [T8, T8 + T2]


def _cfg(tmp_path: Path, faults: str, seed: int = 0) -> Path:
    p = tmp_path / f"faults{seed}.toml"
    # The joint controllers' watchdog is set out of reach here: these tests are about the timing
    # model; test_faults_safety.py is about the reactions.
    p.write_text(f'[run]\ntrajectory = "step"\nseed = {seed}\n[trajectory]\nstep_duration_s = 0.4\n'
                 f'[safety]\nwatchdog_cycles = 100000\n{faults}')
    return p


BABBLE = """
[[faults]]
kind = "babble"
node = "joint_3"
at_cycle = 60
cycles = 40
every_us = 100.0
"""


def test_a_babbling_node_pushes_the_torques_past_the_deadline(tmp_path: Path) -> None:
    tr = simulate(load_config(_cfg(tmp_path, BABBLE)))
    miss = tr["miss"].any(axis=1)
    t_done = tr["t_done_us"]
    # Every 100 us an 8-byte FD frame with id 0x001 wins every arbitration: the six joint states
    # and the torque get the bus only between babbles, and the torque comes after the deadline.
    assert np.flatnonzero(miss).tolist() == list(range(60, 100))
    assert np.all(t_done[60:100] > 1000.0) and np.all(t_done[:60] < 1000.0) and np.all(t_done[100:] < 1000.0)
    (rec,) = tr.summary()["faults"]
    assert (rec["kind"], rec["first_cycle"], rec["last_cycle"], rec["misses"]) == ("babble", 60, 99, 40)
    assert rec["detected_cycle"] == 60 and rec["detection_latency_cycles"] == 0
    # The joint controllers announce each miss streak (EMCY) and applied their policy in each cycle.
    assert sum(n["misses"] for name, n in tr.nodes.items() if name.startswith("joint_")) == 6 * 40


def test_a_babbler_that_leaves_room_only_delays_the_torques(tmp_path: Path) -> None:
    tr = simulate(load_config(_cfg(tmp_path, BABBLE.replace("every_us = 100.0", "every_us = 1000.0"))))
    assert not tr["miss"].any()
    base = simulate(load_config(_cfg(tmp_path, "")))
    assert np.all(tr["t_done_us"][60:100] >= base["t_done_us"][60:100])
    assert np.any(tr["t_done_us"][60:100] > base["t_done_us"][60:100])


def test_a_slow_bus_misses_the_deadline(tmp_path: Path) -> None:
    slow = '[[faults]]\nkind = "bitrate"\nat_s = 0.1\nduration_s = 0.1\nbitrate = 250000\ndata_bitrate = 1000000\n'
    tr = simulate(load_config(_cfg(tmp_path, slow)))
    miss = tr["miss"].any(axis=1)
    assert np.flatnonzero(miss).tolist() == list(range(50, 100))
    # Four times slower: the frames' nominal bits take four times longer, the data bits five times.
    (rec,) = tr.summary()["faults"]
    assert rec["detection_latency_cycles"] == 0 and rec["misses"] == 50


@pytest.mark.parametrize(
    ("faults", "key"),
    [
        ('[[faults]]\nkind = "meteor"\n', "faults.0"),
        ('[[faults]]\nkind = "babble"\nframe = "NO_SUCH_FRAME"\nevery_us = 100.0\n', "faults.0.frame"),
        ('[[faults]]\nkind = "babble"\nat_s = -1.0\nevery_us = 100.0\n', "faults.0.babble.at_s"),
        ('[[faults]]\nkind = "babble"\nprobability = 1.5\nevery_us = 100.0\n', "faults.0.babble.probability"),
        ('[[faults]]\nkind = "babble"\nevery_us = 100.0\nspeed = 3\n', "faults.0.babble.speed"),
        ('[[faults]]\nkind = "bitrate"\nat_cycle = 100000\nbitrate = 500000\n', "faults.0.at_cycle"),
    ],
    ids=["unknown-kind", "unknown-frame", "negative-time", "probability-above-1", "unknown-key", "after-the-end"],
)
def test_bad_fault_configs_exit_2_naming_the_key(tmp_path: Path, capsys: pytest.CaptureFixture, faults: str,
                                                 key: str) -> None:
    assert main(["simulate", str(_cfg(tmp_path, faults)), "--out", str(tmp_path / "never")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and key in err[0], err
    assert not (tmp_path / "never" / "summary.json").exists()


def test_a_babbled_frame_name_is_the_dbc_id() -> None:
    cfg = load_config()
    raw = {**cfg.model_dump(mode="python"), "base_dir": cfg.base_dir,
           "faults": [{"kind": "babble", "frame": "SYNC", "every_us": 500.0}]}
    (b,), _ = timeline_faults(parse_config(raw), default_codec(), 1751)
    assert b.can_id == 0x020 and (b.first, b.last) == (0, 1750)


def test_a_babblers_probability_is_seeded(tmp_path: Path) -> None:
    half = BABBLE.replace("every_us = 100.0", "every_us = 100.0\nprobability = 0.5")
    a = simulate(load_config(_cfg(tmp_path, half)))
    b = simulate(load_config(_cfg(tmp_path, half)))
    c = simulate(load_config(_cfg(tmp_path, half, seed=9)))
    full = simulate(load_config(_cfg(tmp_path, BABBLE)))
    assert np.array_equal(a["t_done_us"], b["t_done_us"])  # the same seed babbles alike
    assert not np.array_equal(a["t_done_us"], c["t_done_us"])  # another seed otherwise
    # Half the frames: the torques come between no babbling and the full flood.
    base = simulate(load_config(_cfg(tmp_path, "")))
    w = slice(60, 100)
    assert np.all(base["t_done_us"][w] <= a["t_done_us"][w]) and np.all(a["t_done_us"][w] <= full["t_done_us"][w])


def test_remembered_cycles_equal_the_computed_ones(tmp_path: Path) -> None:
    """Timeline.torque_done_us remembers a cycle's answer by what decides it: the same float as computing it,
    inside and outside a babbler's window and a slow bus's (seeded, probability < 1), for every heartbeat phase."""
    from hil.sim.build import build_node, load_run

    faults = BABBLE.replace("every_us = 100.0", "every_us = 700.0\nprobability = 0.5") + (
        '[[faults]]\nkind = "bitrate"\nat_cycle = 120\ncycles = 60\nprobability = 0.3\nbitrate = 500000\n')
    cfg, arm, traj = load_run(load_config(_cfg(tmp_path, faults)))
    tl = build_node("dynamics", cfg, arm, traj, default_codec()).timeline
    for _ in range(2):  # the second pass answers from what the first remembered
        for k in range(220):
            for c in (150.0, 151.5):
                assert tl.torque_done_us(k, c) == tl.cycle(k, c)[1][-1]
    assert 0 < len(tl._memo) < 2 * 220
