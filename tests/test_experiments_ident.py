"""The experiments identify, step and gains (hil.experiments): their analysis on synthetic data, and
each on a short run through the full stack (lockstep), as `hil experiment` runs them."""

from __future__ import annotations

import json
import math
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from hil.arm.dynamics import mass_matrix
from hil.arm.model import load_arm
from hil.config import load_config
from hil.control import gains as control_gains
from hil.experiments import common, gains, identify, step
from hil.sim.build import load_run
from hil.sim.reference import simulate
from hil.trajectory import sine_segments, stepped_sine

T = 0.002


@pytest.fixture
def ctx(tmp_path: Path, private_netns: bool) -> Iterator[common.Context]:
    """A stack context of its own (each run on a bus of its own, no recording: the tests judge numbers)."""
    with common.Context(tmp_path / "exp", load_config(), "stack", jobs=2, rerun="off") as c:
        yield c


# -- the stepped sine -----------------------------------------------------------------------------------

def test_stepped_sine_starts_at_rest_and_joins_smoothly() -> None:
    hz, periods = (10.0, 4.0, 1.0), (2, 2, 1)
    tr = stepped_sine(6, 1, hz, periods, velocity=0.2, lead_periods=2)
    assert tr.n_steps == round((0.4 + 0.5 + 1.0) / T) + 1
    q, qd, qdd = tr.q[:, 1], tr.qd[:, 1], tr.qdd[:, 1]
    assert q[0] == qd[0] == qdd[0] == 0.0
    assert np.all(tr.q[:, [0, 2, 3, 4, 5]] == 0)
    # Continuous velocity and acceleration: the finite differences match the analytic derivatives.
    assert np.max(np.abs(np.diff(q) / T - 0.5 * (qd[1:] + qd[:-1]))) < 2e-3
    assert np.max(np.abs(np.diff(qd) / T - 0.5 * (qdd[1:] + qdd[:-1]))) < 0.1
    # Full amplitude in each segment after the fade-in: velocity amplitude 0.2 at every frequency.
    for (a, b), f in zip(sine_segments(hz, periods, 2), hz, strict=True):
        k = slice(round(a / T), round(b / T))
        assert abs(np.max(np.abs(qd[k])) - 0.2) < 1e-3
        assert abs(np.max(np.abs(q[k])) - 0.2 / (2 * math.pi * f)) < 2e-4


def test_the_sines_lock_the_other_joints() -> None:
    cfg = load_config().with_overrides(run={"trajectory": "sines"}, trajectory={"excite_joint": 3})
    eff, _, _ = load_run(cfg)
    assert eff.plant.locked_joints == [1, 2, 4, 5, 6]


# -- identify's analysis ----------------------------------------------------------------------------------

def test_the_fit_recovers_a_sampled_double_integrator_with_a_pendulum() -> None:
    """q = A sin(w t), tau held over each period: G = -1/(J w^2 - k) with the hold's half sample."""
    hz, periods, lead = (10.0, 6.25, 4.0, 2.5, 1.25), (2, 2, 2, 2, 2), 1
    J, k = 0.25, 11.2
    segs = sine_segments(hz, periods, lead)
    n = round(segs[-1, 1] / T) + 1
    q, tau = np.zeros(n), np.zeros(n)
    t = np.arange(n) * T
    for (a, b), f in zip(segs, hz, strict=True):
        m = (t >= a - (1 / f) * (lead if f == hz[0] else 0)) & (t < b)
        w = 2 * math.pi * f
        q[m] = 1e-3 * np.sin(w * (t[m] - a))
        tau[m] = 1e-3 * (k - J * w * w) * np.sin(w * (t[m] - a) + w * T / 2)  # q lags the held torque
    G = identify.frequency_response(q, tau, hz, periods, lead, T)
    fit = identify.fit_double_integrator(hz, G, T)
    assert fit["J"] == pytest.approx(J, rel=1e-3)
    assert fit["k"] == pytest.approx(k, rel=1e-2)
    assert fit["band_hz"] is not None and fit["band_hz"][1] == 10.0


# -- step's analysis -------------------------------------------------------------------------------------

def test_the_analytic_step_is_critically_damped_and_an_underdamped_one_is_not() -> None:
    t = np.arange(0, 3.0, T)
    kp = 40.0
    crit = step.analytic(t, kp, 2 * math.sqrt(kp), 0.1)
    m = step.step_metrics(t, crit, kp, 2 * math.sqrt(kp), 0.1)
    assert m["critically_damped"] and m["overshoot"] < 1e-9
    assert m["rise_time_s"] == pytest.approx(3.3579 / math.sqrt(kp), rel=1e-3)
    under = step.analytic(t, kp, 0.6 * 2 * math.sqrt(kp), 0.1)
    m = step.step_metrics(t, under, kp, 2 * math.sqrt(kp), 0.1)
    assert not m["critically_damped"] and m["overshoot"] > 0.05 and m["zeta_fit"] == pytest.approx(0.6, abs=0.01)


# -- gains' linear analysis -----------------------------------------------------------------------------

def test_the_rigid_sampled_loop_is_limited_at_two_over_the_period_and_a_mode_lowers_it() -> None:
    """kp = 0, tau = -J kv (q_k - q_k-1)/T on J/s^2 under a zero-order hold: z^2 - (1 - a) z + a,
    a = kv T / 2, unstable once a = 1."""
    assert gains.kv_limit(1.0, 1.0, 0.0, 0.0, 0.0, 0.1, 0.0) == pytest.approx(2 / T, rel=1e-3)
    with_mode = gains.kv_limit(1.0, 1.0, 0.0, 0.0, 80.0, 0.1, 0.0003)
    assert with_mode < 0.2 * 2 / T
    assert gains.kv_limit(1.0, 1.0, 0.0, 0.0, 40.0, 0.1, 0.0003) < with_mode  # a lower mode, a lower kv


def test_the_noise_analysis_scales_and_the_mode_filters_the_ripple() -> None:
    """The velocity noise of a quantized encoder differenced over T is quantum / T / sqrt(6) RMS; on a
    rigid joint the link's torque ripple above the loop's bandwidth is the command's, Jc kv times it;
    a low mode attenuates it, a mode near the ripple's band passes more."""
    q = 2 * math.pi / 65536
    rigid = control_gains.noise_rms(1.0, 1.0, 0.0, 0.0, 0.0, 0.3, 0.0, 20.0, q, f_cut=40.0)
    full = control_gains.noise_rms(1.0, 1.0, 0.0, 0.0, 0.0, 0.3, 0.0, 20.0, q)
    assert full["noise"] == pytest.approx(q / T / math.sqrt(6), rel=1e-3)
    assert rigid["link_torque"] == pytest.approx(20.0 * rigid["noise"], rel=0.05)
    low = control_gains.noise_rms(1.0, 1.0, 0.0, 0.0, 40.0, 0.3, 0.0003, 20.0, q, f_cut=40.0)
    high = control_gains.noise_rms(1.0, 1.0, 0.0, 0.0, 200.0, 0.3, 0.0003, 20.0, q, f_cut=40.0)
    assert low["link_torque"] < 0.5 * rigid["link_torque"] < high["link_torque"]
    # The trip, predicted, rises as the mode falls, and stays below the stability limit.
    t_low = gains.kv_trip(1.0, 1.0, 1.0, 0.0, 0.0, 40.0, 0.3, 0.0003, q)
    t_high = gains.kv_trip(1.0, 1.0, 1.0, 0.0, 0.0, 200.0, 0.3, 0.0003, q)
    assert t_high < t_low < gains.kv_limit(1.0, 1.0, 0.0, 0.0, 40.0, 0.3, 0.0003)


# -- through the stack (short runs) ----------------------------------------------------------------------

def test_identification_of_one_joint_through_the_stack(ctx: common.Context) -> None:
    """Joint 2 from 10 to 2.5 Hz on the default plant without its model error (so that the model's
    D(0) is the plant's): J within 5 % of D(0)_22, and within 3 % of it in fact (the 57 Hz structural
mode's onset takes 2 % off at 10 Hz); results.json says it."""
    ctx.base = ctx.base.with_overrides(plant={"mass_error": [0.0] * 6, "inertia_error": [0.0] * 6})
    out = identify.identify(ctx, joints=[2], hz=(10.0, 6.25, 4.0, 2.5), periods=(3, 3, 2, 2))
    common.write_outcome(ctx, "identify", out, 0.0)
    arm = load_arm(ctx.base.drive_path)
    d22 = mass_matrix(arm, np.zeros(arm.n))[1, 1]
    res = json.loads((ctx.out / "results.json").read_text())
    J = res["J_identified"]["2"]
    assert abs(J / d22 - 1) < 0.03, (J, d22)
    assert res["within_10pct"] and res["joints"]["2"]["slope_db_per_decade"] == pytest.approx(-40, abs=2)
    assert (ctx.out / "identify_bode_j2.png").exists()
    # The stack's run is the reference simulation's, bit for bit.
    run = ctx.used["joint2"]
    ref = simulate(run.config)
    for key in ("q", "tau_cmd", "code", "qd_est"):
        assert np.array_equal(run.arrays[key], ref.arrays[key], equal_nan=True), key


def test_step_check_through_the_stack(ctx: common.Context) -> None:
    out = step.step(ctx, joints=[4])
    j4 = out.results["joints"]["4"]
    assert j4["critically_damped"] and j4["overshoot"] <= step.OVERSHOOT_MAX
    assert abs(j4["rise_time_error"]) < step.RISE_TOLERANCE


def test_gains_detection_on_a_short_sweep_through_the_stack(ctx: common.Context) -> None:
    """Joint 2, kv turned up from 5 to 60 in one run: quiet at first, the link-torque ripple trips
    where the linearized loop says, near Table 1's kv / 0.8, far below the loop's stability limit."""
    out = gains.gains(ctx, joints=[2], kv_start=5.0, kv_top=60.0)
    j2 = out.results["joints"]["2"]
    ripple, kv = np.asarray(j2["ramp"]["ripple"]), np.asarray(j2["ramp"]["kv"])
    assert kv[0] == pytest.approx(5.0, rel=0.1) and np.all(ripple[kv < 8] < gains.RIPPLE_FRACTION)
    assert j2["detected_by"] == "ripple"
    assert 0.75 < j2["kv_max"] / j2["kv_trip_linear"] < 1.25
    assert 0.75 < j2["kv_over_table1"] < 1.25
    assert j2["kv_limit_linear"] > 3 * j2["kv_max"]
    assert j2["kv"] == pytest.approx(0.8 * j2["kv_max"]) and j2["kp"] == pytest.approx(j2["kv"] ** 2 / 4)
    assert (ctx.out / "gains_sweep.png").exists()
    # The ramp through the stack is the reference simulation's, bit for bit, the link torque included.
    run = ctx.used["joint2"]
    ref = simulate(run.config)
    for key in ("q_true", "tau_link", "tau_cmd", "qd_est"):
        assert np.array_equal(run.arrays[key], ref.arrays[key], equal_nan=True), key
