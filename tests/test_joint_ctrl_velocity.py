"""The joint controller's velocity estimate over stale encoder counts (realtime mode), as a unit test.

A TMS-320 joint controller estimates velocity by differencing successive encoder counts. In realtime a
cycle's count may be missing when SYNC comes (stale): the controller then keeps its last estimate, and the
next fresh count is differenced against the last fresh one over all the cycles between them:
qd_est = (count difference across the 16-bit wrap) * 2 pi / 65536 / (m T).

All frames go through `feed`, the one place that knows how a node is handed a frame.
Tolerance: 1e-12 relative (the formula in another operation order); a kept estimate is compared exactly.
"""

from __future__ import annotations

import math

import pytest

from hil.config import load_config
from hil.sim.build import build_node, load_run

CPR = 65536
REL = 1e-12
START = 2  # RUN_CONTROL command, hil.node.COMMANDS["START"]
Q_D, QD_D, QDD_D = 0.01, 0.2, 0.0


def feed(node, name: str, now: float, **signals: float) -> list:
    """Hand `node` one decoded frame `name` with its signals, arrived at `now`; the frames it sends back
    (named tuples, see `hil.bus.codec.Codec.frame`)."""
    return node.handlers[name](node.codec.frame(name)(**signals), now)


@pytest.fixture
def joint_1():
    cfg = load_config().with_overrides(run={"mode": "realtime", "scheme": "IJC2"},
                                       controller={"velocity_filter_hz": 0.0})
    cfg, arm, traj = load_run(cfg)
    node = build_node("joint_1", cfg, arm, traj)
    assert cfg.run.mode == "realtime"
    return node, cfg.run.period_s, float(arm.kp[0]), float(arm.kv[0])


def angle(count: int) -> float:
    """The encoder's angle in [-pi, pi), written out here."""
    c = count if count < CPR // 2 else count - CPR
    return c * 2 * math.pi / CPR


def counts_between(now: int, before: int) -> int:
    """Counts moved from `before` to `now` the short way round the 16-bit wrap."""
    d = (now - before) % CPR
    return d - CPR if d >= CPR // 2 else d


# cycle -> the encoder count the plant publishes for it, None = the frame does not come (stale)
SCHEDULE = {0: 65530, 1: 65533, 2: None, 3: None, 4: 5, 5: 5, 6: None, 7: 65535, 8: None, 9: None, 10: None,
            11: 40, 12: 52}


def test_stale_counts_keep_the_estimate_and_the_next_fresh_one_spans_them(joint_1) -> None:
    node, T, kp, kv = joint_1
    feed(node, "RUN_CONTROL", 0.0, command=START, state=0, n_cycles=node.n_cycles, seed=0)
    last_fresh: tuple[int, int] | None = None  # (cycle, count)
    expected = 0.0
    count = None
    seen = []
    for k, c in SCHEDULE.items():
        now = k * T
        feed(node, "SETPOINT_J1", now - T / 2, cycle=k, q_d=Q_D, qd_d=QD_D, qdd_d=QDD_D)
        if c is not None:
            feed(node, "ENCODER_J1", now, cycle=k, count=c)
        sent = feed(node, "SYNC", now + 1e-5, cycle=k)
        if c is not None:
            count = c
            if last_fresh is not None:
                m = k - last_fresh[0]
                expected = counts_between(c, last_fresh[1]) * 2 * math.pi / CPR / (m * T)
                assert node.qd_est == pytest.approx(expected, rel=REL, abs=1e-300), k
            else:
                assert node.qd_est == 0.0  # the first reading has nothing to difference against
            last_fresh = (k, c)
        else:
            assert node.qd_est == expected, k  # stale: the last estimate kept, exactly (not zero)
        state = [f._asdict() for f in sent if f.NAME == "JOINT_STATE_J1"]
        assert len(state) == 1 and state[0]["qd_est"] == node.qd_est, k
        # u_2 = kp (q_d - q) + kv (qd_d - qd_est), on the count held and the estimate kept.
        assert state[0]["u"] == pytest.approx(kp * (Q_D - angle(count)) + kv * (QD_D - expected), rel=REL), k
        seen.append(node.qd_est)
    tr = node.traces()["qd_est_j1"]
    assert list(tr[: len(SCHEDULE)]) == seen
    # The schedule crosses the wrap both ways, spans 2, 3 and 4 cycles, and has a zero and a negative estimate.
    per_count = 2 * math.pi / CPR / T
    assert seen[4] == pytest.approx(8 * per_count / 3, rel=REL)  # 65533 -> 5 over cycles 1..4
    assert seen[7] == pytest.approx(-6 * per_count / 2, rel=REL)  # 5 -> 65535 over cycles 5..7
    assert seen[11] == pytest.approx(41 * per_count / 4, rel=REL)  # 65535 -> 40 over cycles 7..11
    assert seen[5] == 0.0 and seen[6] == 0.0
    stale = sum(c is None for c in SCHEDULE.values())
    assert node.stats()["late_frames"] == stale  # the controller knew it computed on a stale count
