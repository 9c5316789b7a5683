"""`hil experiment gains`: the paper's gain-design procedure (section 4) run on the emulated arm.

1. kp = 0. 2. Raise kv until the velocity-measurement noise excites the unmodeled high-frequency
dynamics: that is kv_max. 3. kv = 0.8 kv_max. 4. kp = kv^2 / 4 (critical damping).

How it is run here. Each joint in turn, the others locked, in one run whose kv knob is turned up
as it goes (`controller.kv_doubling_s`: kv doubles every KV_DOUBLING_S, from KV_START at the end
of the fade-in to beyond KV_TOP): the engineer's procedure, and one run per joint instead of a
sweep of runs. The velocity measurement's noise is the encoder's own: the count difference over
2 ms, quantized to 2 pi / 65536 / T = 0.048 rad/s. A joint at rest keeps its count and measures
exactly 0 (nothing to excite), so the joint is moved slowly, a 2 Hz sine of 0.3 rad/s (IJC3 with
kp = 0: the feedforward J qdd_d moves it, kv damps it), which makes the count change and the
estimate carry its quantization noise.

Detection, in windows of WINDOW samples (half-overlapping) along the run: the link's true velocity
over each period (the plant's q_true differences) and the measurement noise n = qd_est - that
velocity; above F_CUT_HZ (Hann window) the energy of the link's motion (less the commanded qd_d)
is compared with the noise's. The noise "excites the high-frequency dynamics" once the link's
vibration there is as large as the noise driving it (ratio >= 1), or once the torque command
saturates (a loop gone unstable on a mode below F_CUT_HZ). kv_max is the knob's value at the
centre of that window. Below it the ratio grows about in proportion to kv; at it, the loop closed
through the amplifier lag, the structural mode and the sampling delay has no gain margin left,
and the ratio jumps by an order of magnitude.

The same ramp on the rigid plant (no lag, no mode) shows what the sampling and the controller's
sample-to-output delay alone allow (linearized, about 600 1/s with the default 1 ms delay; 2 / T =
1000 1/s without it). The linearized loop's stability limit is computed beside it (`kv_limit`) from
the plant's mode, lag, delay, inertia and viscous friction, which explains the number; and the
mode frequency that would put 0.8 kv_max on Table 1's kv is given (`mode_for_kv`).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from hil.arm.dynamics import gravity, mass_matrix
from hil.arm.model import ArmModel, load_arm
from hil.config import RunConfig
from hil.control.gains import design_from_kv_max
from hil.experiments.common import Context, Outcome, md_table, overrides, pyplot
from hil.plant.model import true_arm

KV_START = 10.0  # 1/s, at the end of the fade-in
KV_DOUBLING_S = 0.5
KV_TOP = 1280.0  # beyond the rigid sampling limit (~1000): the ramp goes on to here
F_CUT_HZ = 40.0  # above every Table 1 velocity loop's bandwidth (110 rad/s = 17.5 Hz)
THRESHOLD = 1.0
WINDOW = 64  # samples: 0.128 s, kv rises 19 % over one
SINE_HZ = 2.0
SINE_VELOCITY = 0.3  # rad/s
FRACTION = 0.8
SATURATED = 0.99  # of the torque limit


def ramp_config(base: RunConfig, n: int, joint: int, rigid: bool = False, kv_start: float = KV_START,
                kv_top: float = KV_TOP) -> RunConfig:
    """Joint `joint` moved slowly under IJC3 with kp = 0 and kv doubling every KV_DOUBLING_S, from
    kv_start at the end of the fade-in to kv_top; the others locked."""
    lead = 1.0 / SINE_HZ
    periods = math.ceil(math.log2(kv_top / kv_start) * KV_DOUBLING_S * SINE_HZ)
    kv0 = kv_start / 2 ** (lead / KV_DOUBLING_S)
    changes: dict[str, Any] = {
        "run.scheme": "IJC3", "run.trajectory": "sines",
        "trajectory.excite_joint": joint, "trajectory.excite_hz": [SINE_HZ], "trajectory.excite_periods": [periods],
        "trajectory.excite_lead_periods": 1, "trajectory.excite_velocity_rad_s": SINE_VELOCITY,
        "controller.kp": [0.0] * n, "controller.kv": [kv0] * n, "controller.kv_doubling_s": KV_DOUBLING_S,
        # An unstable loop saturates its torque; the run is there to see that, not to be stopped.
        "safety.following_error_rad": [3.0] * n,
    }
    if rigid:
        changes |= {"plant.mode_hz": [0.0] * n, "plant.amp_time_constant_s": 0.0}
    return overrides(base, changes)


# -- detection: a pure function on the traces --------------------------------------------------------

def _hf_energy(x: np.ndarray, T: float, f_cut: float) -> float:
    X = np.fft.rfft((x - x.mean()) * np.hanning(x.size))
    f = np.fft.rfftfreq(x.size, T)
    return float(np.sum(np.abs(X[f >= f_cut]) ** 2))


def excitation_ratios(q_true: np.ndarray, qd_est: np.ndarray, qd_d: np.ndarray, T: float, start: int,
                      window: int = WINDOW, f_cut: float = F_CUT_HZ) -> tuple[np.ndarray, np.ndarray]:
    """Per half-overlapping window from cycle `start` on: its centre (cycle) and the RMS above f_cut
    of the link's own velocity (less the commanded one) over the RMS there of the velocity
    measurement's noise. q_true[k] is the true angle at cycle k."""
    n = qd_est.size
    v = np.concatenate([[0.0], np.diff(q_true[:n]) / T])  # the link's mean velocity over each period
    noise, resid = qd_est - v, v - qd_d
    centres, ratios = [], []
    for a in range(start, n - window + 1, window // 2):
        s = slice(a, a + window)
        e_n = _hf_energy(noise[s], T, f_cut)
        e_v = _hf_energy(resid[s], T, f_cut)
        centres.append(a + window // 2)
        ratios.append(math.sqrt(e_v / e_n) if e_n > 0 else (math.inf if e_v > 0 else 0.0))
    return np.asarray(centres), np.asarray(ratios)


def detect(run: Any, joint: int, limit: float) -> dict[str, Any]:
    """Where along a ramp run the noise excites the high-frequency dynamics: the knob's kv there,
    and the ratio along the run."""
    cfg = run.config
    T, c = cfg.run.period_s, cfg.controller
    a, j = run.arrays, joint - 1
    start = round(1 / SINE_HZ / T)

    def kv_at(k: np.ndarray | int) -> np.ndarray:
        return c.kv[j] * 2.0 ** (np.asarray(k) * T / c.kv_doubling_s)

    centres, ratios = excitation_ratios(a["q_true"][:, j], a["qd_est"][:, j], a["qd_d"][:, j], T, start)
    tau = a["tau_cmd"][:, j]
    sat = np.flatnonzero(~np.isfinite(tau[start:]) | (np.abs(tau[start:]) >= SATURATED * limit))
    hit = np.flatnonzero(ratios >= THRESHOLD)
    k_ratio = int(centres[hit[0]]) if hit.size else None
    k_sat = int(start + sat[0]) if sat.size else None
    ks = [k for k in (k_ratio, k_sat) if k is not None]
    k = min(ks) if ks else None
    return {"kv_max": float(kv_at(k)) if k is not None else math.nan, "cycle": k,
            "by": None if k is None else ("saturation" if k == k_sat else "vibration"),
            "kv": kv_at(centres).tolist(), "ratio": [min(float(r), 1e9) for r in ratios]}


# -- the linearized loop: why kv_max is where it is -----------------------------------------------------

def _expm(M: np.ndarray) -> np.ndarray:
    norm = float(np.linalg.norm(M, 1))
    s = max(0, math.ceil(math.log2(norm)) + 1) if norm > 0 else 0
    A = M / 2**s
    E, term = np.eye(len(M)), np.eye(len(M))
    for k in range(1, 20):
        term = term @ A / k
        E = E + term
    for _ in range(s):
        E = E @ E
    return E


def kv_limit(Jp: float, Jc: float, b: float, k: float, f_mode: float, zeta: float, t_amp: float,
             T: float = 0.002, delay: float = 0.0) -> float:
    """The largest stable kv of tau = -Jc kv (q_k - q_k-1)/T on one joint: inertia Jp, viscous b,
    gravity stiffness k, amplifier lag t_amp, one mode (f_mode, zeta), the torque held over T and
    applied `delay` s after the sample (the previous one held until then)."""
    # x = [q, qd, ta, y, yd]; the input is the held torque command.
    A, B = np.zeros((5, 5)), np.zeros(5)
    A[0, 1], A[1, 0], A[1, 1] = 1.0, -k / Jp, -b / Jp
    if t_amp > 0:
        A[2, 2], B[2] = -1 / t_amp, 1 / t_amp
    if f_mode > 0:
        w = 2 * math.pi * f_mode
        A[3, 4], A[4, 3], A[4, 4] = 1.0, -w * w, -2 * zeta * w
        if t_amp > 0:
            A[4, 2] = w * w
        else:
            B[4] = w * w
        A[1, 3] = 1 / Jp
    elif t_amp > 0:
        A[1, 2] = 1 / Jp
    else:
        B[1] = 1 / Jp

    def hold(t: float) -> tuple[np.ndarray, np.ndarray]:
        M = np.zeros((6, 6))
        M[:5, :5], M[:5, 5] = A * t, B * t
        E = _expm(M)
        return E[:5, :5], E[:5, 5]

    E1, G1 = hold(delay)  # the previous command, until the delay has passed
    E2, G2 = hold(T - delay)
    Ad, B_prev, B_now = E2 @ E1, E2 @ G1, G2

    def radius(kv: float) -> float:
        # z = [x (5), q_k-1, u_k-1]; u_k = -Jc kv (q_k - q_k-1) / T.
        K = np.zeros(7)
        K[0], K[5] = -Jc * kv / T, Jc * kv / T
        Acl = np.zeros((7, 7))
        Acl[:5, :5] = Ad
        Acl[:5, :] += np.outer(B_now, K)
        Acl[:5, 6] += B_prev
        Acl[5, 0] = 1.0
        Acl[6, :] = K
        ev = np.linalg.eigvals(Acl)
        ev = ev[np.abs(ev - 1) > 1e-6]  # kp = 0: the position itself is not held
        return float(np.max(np.abs(ev)))

    lo, hi = 0.1, 20_000.0
    if radius(hi) < 1:
        return math.inf
    for _ in range(60):
        mid = math.sqrt(lo * hi)
        lo, hi = (mid, hi) if radius(mid) < 1 else (lo, mid)
    return lo


def mode_for_kv(target: float, Jp: float, Jc: float, b: float, k: float, zeta: float, t_amp: float,
                f_now: float, T: float = 0.002, delay: float = 0.0) -> float:
    """The mode frequency (damping fixed) whose stability limit is `target`."""
    lo, hi = 1.0, max(f_now, 1.0) * 4
    for _ in range(40):
        mid = math.sqrt(lo * hi)
        lo, hi = (mid, hi) if kv_limit(Jp, Jc, b, k, mid, zeta, t_amp, T, delay) < target else (lo, mid)
    return lo


def linear_analysis(base: RunConfig, arm: ArmModel, kv_table: list[float]) -> dict[str, list[float]]:
    plant, p, T = true_arm(arm, base.plant), base.plant, base.run.period_s
    q0 = np.zeros(arm.n)
    Jp = np.diag(mass_matrix(plant, q0))
    out: dict[str, list[float]] = {"kv_limit": [], "kv_limit_rigid": [], "mode_hz_for_table1": []}
    for j in range(arm.n):
        dq = np.zeros(arm.n)
        dq[j] = 1e-6
        kg = float((gravity(plant, dq)[j] - gravity(plant, -dq)[j]) / 2e-6)
        args = (float(Jp[j]), float(arm.J[j]), float(p.viscous_nms[j]), kg)
        d = p.dac_delay_s
        out["kv_limit"].append(kv_limit(*args, p.mode_hz[j], p.mode_damping[j], p.amp_time_constant_s, T, d))
        out["kv_limit_rigid"].append(kv_limit(*args, 0.0, 0.1, 0.0, T, d))
        out["mode_hz_for_table1"].append(mode_for_kv(kv_table[j] / FRACTION, *args, p.mode_damping[j],
                                                     p.amp_time_constant_s, p.mode_hz[j] or 100.0, T, d))
    return out


# -- the experiment -------------------------------------------------------------------------------------

def gains(ctx: Context, joints: list[int] | None = None, kv_start: float = KV_START,
          kv_top: float = KV_TOP) -> Outcome:
    arm = load_arm(ctx.base.drive_path)
    n = arm.n
    joints = joints or list(range(1, n + 1))
    lim = {j: float(arm.torque_limit[j - 1]) for j in joints}
    jobs = [(f"joint{j}", ramp_config(ctx.base, n, j, False, kv_start, kv_top)) for j in joints]
    jobs += [(f"joint{j}_rigid", ramp_config(ctx.base, n, j, True, kv_start, kv_top)) for j in joints]
    runs = ctx.run_many(jobs)
    found = {j: detect(runs[f"joint{j}"], j, lim[j]) for j in joints}
    rigid = {j: detect(runs[f"joint{j}_rigid"], j, lim[j]) for j in joints}
    kv_table = [float(x) for x in arm.kv]
    kp_table = [float(x) for x in arm.kp]
    lin = linear_analysis(ctx.base, arm, kv_table)
    per_joint: dict[str, Any] = {}
    rows = []
    for j in joints:
        i = j - 1
        kv_max = found[j]["kv_max"]
        kp_d, kv_d = (float(x) for x in design_from_kv_max(kv_max, FRACTION))
        per_joint[str(j)] = {
            "kv_max": kv_max, "detected_by": found[j]["by"], "kv": kv_d, "kp": kp_d,
            "kv_table1": kv_table[i], "kp_table1": kp_table[i], "kv_over_table1": kv_d / kv_table[i],
            "kv_max_rigid": rigid[j]["kv_max"], "rigid_detected_by": rigid[j]["by"],
            "kv_limit_linear": lin["kv_limit"][i], "kv_limit_rigid_linear": lin["kv_limit_rigid"][i],
            "mode_hz": ctx.base.plant.mode_hz[i], "mode_damping": ctx.base.plant.mode_damping[i],
            "mode_hz_for_table1": lin["mode_hz_for_table1"][i],
            "ramp": {"kv": found[j]["kv"], "ratio": found[j]["ratio"]},
            "ramp_rigid": {"kv": rigid[j]["kv"], "ratio": rigid[j]["ratio"]},
        }
        rows.append([j, _kv(kv_max), _kv(kv_d), _kv(kp_d), f"{kv_table[i]:g}", f"{kp_table[i]:g}",
                     f"{kv_d / kv_table[i]:.2f}", _kv(rigid[j]["kv_max"]), f"{lin['kv_limit'][i]:.4g}",
                     f"{lin['kv_limit_rigid'][i]:.4g}", f"{ctx.base.plant.mode_hz[i]:g} Hz",
                     f"{lin['mode_hz_for_table1'][i]:.3g} Hz"])
    fig = _plot(ctx, per_joint, kv_table)
    table = md_table(["joint", "kv_max (found)", "kv = 0.8 kv_max", "kp = kv^2/4", "Table 1 kv", "Table 1 kp",
                      "kv / Table 1", "kv_max, rigid plant", "linear stability limit", "same, rigid",
                      "mode now", "mode for Table 1's kv (same damping)"], rows)
    near = all(0.67 <= p["kv_over_table1"] <= 1.5 for p in per_joint.values())
    results = {"procedure": {"kv_start": kv_start, "kv_top": kv_top, "kv_doubling_s": KV_DOUBLING_S,
                             "window_cycles": WINDOW, "f_cut_hz": F_CUT_HZ, "threshold": THRESHOLD,
                             "fraction": FRACTION, "sine_hz": SINE_HZ, "sine_velocity_rad_s": SINE_VELOCITY},
               "near_table1": near, "joints": per_joint}
    return Outcome(results, _report(table, fig, per_joint, near), [fig])


def _kv(x: float) -> str:
    return "not found" if not math.isfinite(x) else f"{x:.4g}"


def run(ctx: Context) -> Outcome:
    return gains(ctx)



def _plot(ctx: Context, per_joint: dict[str, Any], kv_table: list[float]) -> Any:
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(7.0, 4.6))
    for key, p in per_joint.items():
        j = int(key)
        c = f"C{j - 1}"
        ax.loglog(p["ramp"]["kv"], np.minimum(p["ramp"]["ratio"], 1e3), "-", color=c, lw=1.2, label=f"joint {j}")
        ax.loglog(p["ramp_rigid"]["kv"], np.minimum(p["ramp_rigid"]["ratio"], 1e3), ":", color=c, lw=1)
        ax.axvline(kv_table[j - 1] / FRACTION, color=c, ls="--", lw=0.8)
    ax.axhline(THRESHOLD, color="k", lw=1)
    ax.set_xlabel("kv (1/s), kp = 0, turned up during the run")
    ax.set_ylabel(f"link vibration / velocity noise above {F_CUT_HZ:g} Hz")
    ax.set_title("raising kv: where the noise excites the unmodeled dynamics\n"
                 "(dotted: the rigid plant; dashed: Table 1's kv / 0.8, the paper's kv_max)", fontsize=9)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    path = ctx.figure("gains_sweep")
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _report(table: str, fig: Any, per_joint: dict[str, Any], near: bool) -> str:
    p = list(per_joint.values())
    ratios = ", ".join(f"{x['kv_over_table1']:.1f}" for x in p)
    verdict = ("The procedure lands within a factor 1.5 of Table 1's kv on every joint." if near else
               f"**The procedure does not land near Table 1's kv**: the designed kv is {ratios} times Table 1's "
               "(joints in order).")
    trip = [x["kv_max"] / x["kv_limit_linear"] for x in p if math.isfinite(x["kv_max"])]
    over = [x["kv_limit_linear"] / (x["kv_table1"] / FRACTION) for x in p]
    rig = [x["kv_max_rigid"] / x["kv_max"] for x in p if math.isfinite(x["kv_max"])]
    span = f"{100 * min(trip):.0f}-{100 * max(trip):.0f} %" if trip else "-"
    rise = 100 * (2 ** (WINDOW * 0.002 / KV_DOUBLING_S) - 1)
    lo_r = min(x["kv_limit_rigid_linear"] for x in p)
    hi_r = max(x["kv_limit_rigid_linear"] for x in p)
    rig_span = (f"{min(rig):.1f}-{max(rig):.1f} times higher" if rig and all(math.isfinite(r) for r in rig)
                else "higher, or not at all below the top of the ramp,")
    return f"""## Gain design (the paper's section 4) on the emulated arm

kp = 0; kv turned up during one run per joint (doubling every {KV_DOUBLING_S:g} s from {KV_START:g} 1/s), each joint
alone (the others locked) while it moves slowly (a {SINE_HZ:g} Hz sine at {SINE_VELOCITY:g} rad/s: at rest the encoder
count does not change and the velocity estimate carries no noise at all). The noise
"excites the high-frequency dynamics" once the link's own vibration above {F_CUT_HZ:g} Hz (from the
plant's true angle) is as large as the velocity-measurement noise there (the count difference
less the true velocity), in windows of {WINDOW} cycles, or once the torque saturates. kv_max is the
knob's value there. Then kv = {FRACTION:g} kv_max and kp = kv^2/4.

{table}
{verdict}

**The mechanism.** The noise is the encoder quantum differenced over one period, 0.048 rad/s,
broadband up to 250 Hz; kv turns it into a torque J kv n. Below kv_max the link's vibration grows
about in proportion to kv (the straight part of each curve). Near the loop's stability limit, closed
through the amplifier lag, the structural mode, the hold and the delay, the ratio jumps by an order
of magnitude and the torque saturates. The ramp trips at {span} of the linearized loop's limit
(column "linear stability limit": the plant's mode, lag, delay, inertia and viscous friction,
without quantization; kv rises {rise:.0f} % over one window). The same ramp on the rigid plant
(no lag, no mode) trips {rig_span}: its limits are the sampling and the controller's
sample-to-output delay (linearized: {lo_r:.0f}-{hi_r:.0f} 1/s; 2/T = 1000 1/s without the delay).
Where the two are far apart the structural mode sets kv_max; where they are close, the delay does.

**Against Table 1.** A mode at f with damping zeta limits kv to roughly 2 zeta (2 pi f) times a
phase factor (the loop's phase crossover lies below the mode, where the zero-order hold, the
difference and the sample-to-output delay take much of the phase). The plant's modes put that limit
{min(over):.1f}-{max(over):.1f} times above Table 1's kv / {FRACTION:g}; the last column gives the mode frequency (same
damping) that would put {FRACTION:g} kv_max on Table 1's kv (docs/paper/gains.md discusses it).

![gain sweep]({fig.name})
"""
