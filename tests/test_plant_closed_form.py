"""The plant's physics against closed forms, one effect at a time (issue 6: tests that catch wrong physics).

Each test drives `hil.plant.model.Plant` with one joint free and the others locked (or all locked), with
everything but the effect under test switched off, and compares what it measures from the trace with the
closed form. The effective inertia J_eff of the free joint is the true arm's D(q)_jj from Pinocchio's CRBA
on the URDF, not from hil. Joints 1 and 2 turn about vertical axes, so gravity never acts on them; with
only one joint moving, its own Coriolis/centrifugal term is zero too (D_jj does not depend on q_j), so the
free joint obeys J_eff qdd = tau exactly.

Tolerances are stated with each test: 1 % for the closed-form checks (the measurements agree far
better than that: RK4 at these step sizes is exact to many digits), 1e-9 relative for the mass matrix.
State layout of the plant (hil/plant/physics.py): x = [q, qd, ta, y, yd], each n long.
"""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

import hil
from hil.config import PlantSection
from hil.plant.model import Plant, true_arm

pin = pytest.importorskip("pinocchio")

N = 6
ZERO6 = [0.0] * N
REL = 0.01  # 1 %: the tolerance of every closed-form check in this file
D_REL = 1e-9  # the mass-matrix check, relative to the largest entry
# The locked joints sit away from home, so J_eff is not simply Table 1's J (D at home).
Q_LOCKED = np.array([0.0, 0.8, -0.6, 0.5, 0.9, -0.4])


@pytest.fixture(scope="module")
def arm() -> hil.ArmModel:
    return hil.load_arm()


@pytest.fixture(scope="module")
def pin_model(arm: hil.ArmModel):
    return pin.buildModelFromUrdf(str(arm.urdf_path))


def pin_mass_matrix(model, q: np.ndarray) -> np.ndarray:
    """The full, symmetric joint-space inertia matrix from Pinocchio's CRBA."""
    data = model.createData()
    D = pin.crba(model, data, np.asarray(q, dtype=float))
    return np.triu(D) + np.triu(D, 1).T  # crba fills the upper triangle


def plant_with(arm: hil.ArmModel, period: float, substeps: int, **cfg: object) -> Plant:
    """A plant with every effect off (no errors, friction, lag, mode) except what `cfg` turns on."""
    base = {"viscous_nms": ZERO6, "coulomb_nm": ZERO6, "amp_time_constant_s": 0.0, "mode_hz": ZERO6,
            "substeps": substeps}
    return Plant(arm, PlantSection(**{**base, **cfg}), period)


def free_one(free: int) -> list[int]:
    """locked_joints (1-based) for only `free` (1-based) moving."""
    return [j for j in range(1, N + 1) if j != free]


def run_free(plant: Plant, free: int, qd0: float, cycles: int) -> tuple[np.ndarray, np.ndarray]:
    """Start at Q_LOCKED with the free joint spinning at qd0 and no torque; (t, qd) per period, t = 0 first."""
    j = free - 1
    locked = [i - 1 for i in plant.cfg.locked_joints]
    plant.x[:N] = Q_LOCKED
    plant.x[N + j] = qd0
    t, v = [0.0], [plant.qd[j]]
    for k in range(1, cycles + 1):
        plant.step()
        t.append(k * plant.period)
        v.append(plant.qd[j])
        assert np.all(plant.q[locked] == Q_LOCKED[locked])
    return np.array(t), np.array(v)


# -- friction ------------------------------------------------------------------------------------------------

@pytest.mark.parametrize(("free", "b"), [(1, 20.0), (2, 3.0)])
def test_viscous_friction_decays_exponentially(arm: hil.ArmModel, pin_model, free: int, b: float) -> None:
    """Only viscous friction b: qd(t) = qd0 exp(-b / J_eff t). The rate fitted from the trace is b / J_eff
    within 1 %."""
    j = free - 1
    J_eff = pin_mass_matrix(pin_model, Q_LOCKED)[j, j]
    visc = list(ZERO6)
    visc[j] = b
    plant = plant_with(arm, 0.002, 8, viscous_nms=visc, locked_joints=free_one(free))
    t, v = run_free(plant, free, 1.5, 500)  # 1 s: about 1.5 time constants
    assert np.all(v > 0) and np.all(np.diff(v) < 0)
    rate = -np.polyfit(t, np.log(v), 1)[0]  # least-squares slope of log qd
    assert rate == pytest.approx(b / J_eff, rel=REL)
    # The fit is not hiding a shape error: the whole trace is the exponential, to 1 % of qd0.
    assert np.abs(v - 1.5 * np.exp(-b / J_eff * t)).max() < REL * 1.5
    assert abs(J_eff - arm.J[j]) > 0.01 * arm.J[j]  # away from home: J_eff is not Table 1's J


@pytest.mark.parametrize(("free", "C"), [(1, 20.0), (2, 3.0)])
def test_coulomb_friction_decelerates_at_c_over_j(arm: hil.ArmModel, pin_model, free: int, C: float) -> None:
    """Only Coulomb friction C (smoothing eps = 1e-3 rad/s, 2000x below qd0): while qd >> eps the deceleration
    is C / J_eff, and the joint stops at t = qd0 J_eff / C; both within 1 %."""
    j = free - 1
    J_eff = pin_mass_matrix(pin_model, Q_LOCKED)[j, j]
    eps, qd0 = 1e-3, 2.0
    coul = list(ZERO6)
    coul[j] = C
    plant = plant_with(arm, 0.001, 8, coulomb_nm=coul, coulomb_smoothing_rad_s=eps, locked_joints=free_one(free))
    t_stop = qd0 * J_eff / C
    t, v = run_free(plant, free, qd0, int(1.3 * t_stop / 0.001))
    fast = v > 20 * eps  # tanh(20) = 1 - 8e-18: the friction is C there
    decel = -np.polyfit(t[fast], v[fast], 1)[0]
    assert decel == pytest.approx(C / J_eff, rel=REL)
    stopped = t[np.argmax(v < 2 * eps)]  # the first sample below 2 eps
    assert stopped == pytest.approx(t_stop, rel=REL)
    assert np.abs(v[t > 1.1 * t_stop]).max() < 1e-6  # and stays stopped, without reversing
    assert v.min() > -1e-9


# -- the DAC delay -----------------------------------------------------------------------------------------------

@pytest.mark.parametrize(("free", "delay"), [(1, 0.001), (2, 0.00025), (2, 0.0)])
def test_dac_delay_holds_the_previous_torque(arm: hil.ArmModel, pin_model, free: int, delay: float) -> None:
    """A torque step written in cycle 0 acts only after dac_delay_s d: at t_1 the free joint (at rest, rigid,
    no friction) has qd = tau (T - d) / J_eff and q = tau (T - d)^2 / (2 J_eff); in cycle 1 the torque acts
    all period long, and a torque removed in cycle 2 still acts for d. All within 1 %."""
    j, T, tau = free - 1, 0.002, 5.0
    J_eff = pin_mass_matrix(pin_model, Q_LOCKED)[j, j]
    plant = plant_with(arm, T, 8, locked_joints=free_one(free), dac_delay_s=delay)
    plant.x[:N] = Q_LOCKED
    plant.tau_cmd[j] = tau
    plant.step()
    a = tau / J_eff
    assert plant.qd[j] == pytest.approx(a * (T - delay), rel=REL)
    assert plant.q[j] - Q_LOCKED[j] == pytest.approx(0.5 * a * (T - delay) ** 2, rel=REL)
    plant.step()
    assert plant.qd[j] == pytest.approx(a * (2 * T - delay), rel=REL)
    plant.tau_cmd[j] = 0.0
    plant.step()
    assert plant.qd[j] == pytest.approx(a * 2 * T, rel=REL)  # the removed torque acted for d more


def test_dac_delay_must_be_whole_substeps() -> None:
    from hil.config import load_config
    from hil.errors import ConfigError

    cfg = load_config().with_overrides(timing={"dac_latch": "fixed"})
    with pytest.raises(ConfigError, match=r"plant\.dac_delay_s"):
        cfg.with_overrides(plant={"dac_delay_s": 0.0003})  # 8 substeps of 0.25 ms
    with pytest.raises(ConfigError, match=r"plant\.dac_delay_s"):
        cfg.with_overrides(plant={"dac_delay_s": 0.002})  # a whole period
    assert cfg.with_overrides(plant={"dac_delay_s": 0.00075}).plant.dac_delay_s == 0.00075


@pytest.mark.parametrize(("scheme", "deadline_us", "joint_us", "want"),
                         [("CT3", 1000.0, 30.0, 0.001), ("RCT1", 1000.0, 30.0, 0.001), ("IJC3", 1000.0, 30.0, 0.0),
                          ("CT2", 600.0, 30.0, 0.0005), ("IJC2", 1000.0, 200.0, 0.00025)])
def test_dac_latch_compute_is_when_the_torque_is_ready(scheme: str, deadline_us: float, joint_us: float,
                                                       want: float) -> None:
    """timing.dac_latch = "compute": the deadline under CT and RCT, the joint's own compute under IJC, to the
    nearest 0.25 ms substep; the effective config states it as a fixed delay."""
    from hil.config import load_config
    from hil.sim.build import load_run

    cfg = load_config().with_overrides(run={"scheme": scheme}, timing={"dac_latch": "compute",
                                       "deadline_us": deadline_us, "joint_compute_us": joint_us})
    eff, _, _ = load_run(cfg)
    assert eff.timing.dac_latch == "fixed" and eff.plant.dac_delay_s == pytest.approx(want, abs=1e-15)


def test_dac_latch_compute_refuses_a_given_delay() -> None:
    from hil.config import load_config
    from hil.errors import ConfigError

    with pytest.raises(ConfigError, match=r"plant\.dac_delay_s"):
        load_config().with_overrides(timing={"dac_latch": "compute"}, plant={"dac_delay_s": 0.0005})


# -- the amplifier and the structural mode ---------------------------------------------------------------------

@pytest.mark.parametrize("t_amp", [3e-4, 1e-3])
def test_amplifier_time_constant_from_step(arm: hil.ArmModel, t_amp: float) -> None:
    """A DAC step through the amplifier lag alone: ta = x[2n+j] reaches 1 - 1/e = 63.2 % of the command at
    t = t_amp, within 1 %. Sampled every 1 us (h / t_amp <= 1/300), crossing interpolated linearly."""
    j = 2
    dt = 1e-6
    plant = plant_with(arm, dt, 1, amp_time_constant_s=t_amp, locked_joints=list(range(1, N + 1)))
    plant.set_dac(j, 10000.0)
    target = (1 - math.exp(-1)) * plant.tau_cmd[j]
    ta = [0.0]
    while ta[-1] < target:
        plant.step()
        ta.append(plant.x[2 * N + j])
    k = len(ta) - 1  # ta[k-1] < target <= ta[k]
    t63 = (k - 1 + (target - ta[k - 1]) / (ta[k] - ta[k - 1])) * dt
    assert t63 == pytest.approx(t_amp, rel=REL)
    assert np.all(plant.q == 0.0)


def _crossings(t: np.ndarray, e: np.ndarray) -> np.ndarray:
    """Times where e changes sign, by linear interpolation."""
    i = np.nonzero(np.sign(e[:-1]) * np.sign(e[1:]) < 0)[0]
    return t[i] - e[i] * (t[i + 1] - t[i]) / (e[i + 1] - e[i])


def _extremes(e: np.ndarray, crossings_idx: np.ndarray) -> np.ndarray:
    """|e| at each extreme between successive sign changes, refined by a parabola through three samples."""
    out = []
    for a, b in itertools.pairwise(crossings_idx):
        seg = np.abs(e[a + 1 : b + 1])
        m = int(np.argmax(seg)) + a + 1
        y0, y1, y2 = abs(e[m - 1]), abs(e[m]), abs(e[m + 1])
        out.append(y1 + (y0 - y2) ** 2 / (8 * (2 * y1 - y0 - y2)))  # vertex of the parabola
    return np.array(out)


@pytest.mark.parametrize(("joint", "hz", "zeta"), [(1, 80.0, 0.1), (4, 200.0, 0.05), (6, 220.0, 0.3)])
def test_structural_mode_frequency_and_damping(arm: hil.ArmModel, joint: int, hz: float, zeta: float) -> None:
    """The mode's free response to a DAC step (amplifier lag off, every joint locked): the applied torque
    y = x[3n+j] rings about the command as exp(-zeta w t) cos(w_d t). The damped frequency w_d from the
    zero crossings and zeta from the logarithmic decrement of successive extremes give back mode_hz and
    mode_damping within 1 %. Sampled at 400 points per period, RK4 step w h <= 0.004."""
    j = joint - 1
    f_d = hz * math.sqrt(1 - zeta**2)
    dt = 1.0 / (400 * f_d)
    modes, damp = list(ZERO6), [0.05] * N
    modes[j], damp[j] = hz, zeta
    plant = plant_with(arm, dt, 4, mode_hz=modes, mode_damping=damp, locked_joints=list(range(1, N + 1)))
    plant.set_dac(j, 8000.0)
    tau = plant.tau_cmd[j]
    # Until the ringing is 1e-6 of the step: enough half cycles, before round-off matters.
    n_steps = int(math.log(1e6) / (zeta * 2 * math.pi * hz) / dt)
    e = np.empty(n_steps + 1)
    e[0] = 0.0 - tau
    for k in range(1, n_steps + 1):
        plant.step()
        e[k] = plant.x[3 * N + j] - tau
    t = np.arange(n_steps + 1) * dt
    zc = _crossings(t, e)
    assert len(zc) >= 4
    half = np.diff(zc)  # pi / w_d each
    f_meas = 1.0 / (2.0 * half.mean())
    assert np.ptp(half) < REL * half.mean()  # evenly spaced: one frequency
    idx = np.nonzero(np.sign(e[:-1]) * np.sign(e[1:]) < 0)[0]
    peaks = _extremes(e, idx)
    delta_half = np.log(peaks[:-1] / peaks[1:])  # decrement over half a period: zeta pi / sqrt(1 - zeta^2)
    d = float(delta_half.mean())
    zeta_meas = d / math.sqrt(math.pi**2 + d**2)
    assert zeta_meas == pytest.approx(zeta, rel=REL)
    assert f_meas == pytest.approx(f_d, rel=REL)
    assert f_meas / math.sqrt(1 - zeta_meas**2) == pytest.approx(hz, rel=REL)
    assert np.all(plant.q == 0.0)
    assert abs(e[-1]) < 1e-5 * abs(tau)  # unit DC gain: y settles on the command


# -- mass and inertia errors, payload ----------------------------------------------------------------------------

def pin_true_model(base, mass_error, inertia_error, payload_kg=0.0, payload_com=(0.0, 0.0, 0.0)):
    """Pinocchio's URDF model changed independently of hil: each body's mass and rotational inertia about
    its COM scaled by (1 + error), the payload a point mass added to the last body (pinocchio.Inertia's
    + is the parallel-axis merge)."""
    model = base.copy()
    for i in range(1, model.njoints):
        I = model.inertias[i]
        model.inertias[i] = pin.Inertia(I.mass * (1 + mass_error[i - 1]), I.lever.copy(),
                                        I.inertia * (1 + inertia_error[i - 1]))
    if payload_kg > 0:
        last = model.njoints - 1
        model.inertias[last] = model.inertias[last] + pin.Inertia(payload_kg, np.array(payload_com), np.zeros((3, 3)))
    return model


ME = [0.05, -0.04, 0.06, 0.05, -0.05, 0.04]
IE = [0.08, 0.03, -0.07, 0.1, -0.02, 0.06]
PAYLOAD = (2.5, (0.03, -0.02, 0.12))


@pytest.mark.parametrize(
    ("mass_error", "inertia_error", "payload"),
    [(ME, ZERO6, None), (ZERO6, IE, None), (ZERO6, ZERO6, PAYLOAD), (ME, IE, PAYLOAD)],
    ids=["mass", "inertia", "payload", "all"],
)
def test_true_arm_mass_matrix_against_pinocchio(arm: hil.ArmModel, pin_model, mass_error, inertia_error,
                                                payload) -> None:
    """D of true_arm(nominal, cfg) (hil's CRBA) against Pinocchio's CRBA on the independently changed model,
    at home and at five random q: max |D_hil - D_pin| <= 1e-9 of max |D_pin|."""
    kw: dict[str, object] = {"mass_error": mass_error, "inertia_error": inertia_error}
    if payload:
        kw["payload_kg"], kw["payload_com_m"] = payload
    true = true_arm(arm, PlantSection(**kw))
    model = pin_true_model(pin_model, mass_error, inertia_error, *(payload or ()))
    rng = np.random.default_rng(6)
    for q in [np.zeros(N), *rng.uniform(-np.pi, np.pi, (5, N))]:
        Dh, Dp = hil.mass_matrix(true, q), pin_mass_matrix(model, q)
        assert np.abs(Dh - Dp).max() <= D_REL * np.abs(Dp).max(), q
        # The errors are really there: the true arm is not the nominal one.
        assert np.abs(Dp - pin_mass_matrix(pin_model, q)).max() > 1e-4 * np.abs(Dp).max()
