"""Gain design of section 4: critical damping, kv from 80 % of the largest usable kv.

And the linearized velocity loop of one joint behind it (kp = 0, tau = -Jc kv (q_k - q_k-1) / T, the
others locked), which says where the procedure's kv_max comes from: its stability limit (`kv_limit`),
and how large the structural vibration that the encoder's quantization noise drives through it is
(`noise_rms`), at the encoder and in the torque reaching the link, as a function of kv, the mode
(f, zeta), the amplifier lag and the sample-to-output delay.
"""

from __future__ import annotations

import math

import numpy as np


def critical_kv(kp: np.ndarray | float) -> np.ndarray:
    """kv = 2 sqrt(kp): the double root of s^2 + kv s + kp."""
    return 2.0 * np.sqrt(np.asarray(kp, dtype=float))


def kp_for_critical(kv: np.ndarray | float) -> np.ndarray:
    return np.asarray(kv, dtype=float) ** 2 / 4.0


def design_from_kv_max(kv_max: np.ndarray | float, fraction: float = 0.8) -> tuple[np.ndarray, np.ndarray]:
    """Steps 3-4 of the procedure: kv = 0.8 kv_max, then kp from critical damping."""
    kv = fraction * np.asarray(kv_max, dtype=float)
    return kp_for_critical(kv), kv


def damping_ratio(kp: np.ndarray | float, kv: np.ndarray | float) -> np.ndarray:
    """zeta of s^2 + kv s + kp; 1 is critical."""
    return np.asarray(kv, dtype=float) / (2.0 * np.sqrt(np.asarray(kp, dtype=float)))


# -- one joint's velocity loop, linearized -----------------------------------------------------------------

def expm(M: np.ndarray) -> np.ndarray:
    """exp(M) by scaling and squaring a Taylor series (small matrices; no scipy)."""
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


def joint_discrete(Jp: float, b: float, k: float, f_mode: float, zeta: float, t_amp: float, T: float,
                   delay: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One joint of the plant (hil.plant.physics) sampled every T: x = [q, qd, ta, y, yd] (inertia Jp,
    viscous b, gravity stiffness k, amplifier lag t_amp, one mode (f_mode, zeta) whose output y is the
    torque reaching the link), the command held over the period and applied `delay` s after the
    sample (the previous one held until then): x_k+1 = Ad x_k + B_prev u_k-1 + B_now u_k."""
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
        E = expm(M)
        return E[:5, :5], E[:5, 5]

    E1, G1 = hold(delay)
    E2, G2 = hold(T - delay)
    return E2 @ E1, E2 @ G1, G2


def link_torque_row(f_mode: float, t_amp: float) -> np.ndarray:
    """Which state of `joint_discrete` is the torque reaching the link (None: the held command)."""
    c = np.zeros(5)
    if f_mode > 0:
        c[3] = 1.0
    elif t_amp > 0:
        c[2] = 1.0
    return c


def noise_rms(Jp: float, Jc: float, b: float, k: float, f_mode: float, zeta: float, t_amp: float,
              kv: float, quantum: float, T: float = 0.002, delay: float = 0.0, f_cut: float = 0.0,
              n_freq: int = 2000) -> dict[str, float]:
    """RMS above f_cut, in the closed loop tau = -Jc kv (qm_k - qm_k-1) / T with qm = q + e, of what
    the encoder's quantization error e (white, uniform over one `quantum`: variance quantum^2 / 12)
    drives: the link's angle at the encoder (`q`, rad), the torque reaching the link (`link_torque`,
    the mode's output, N m), the torque command (`command`), and the velocity noise itself (`noise`,
    rad/s). Only meaningful below the loop's stability limit (`kv_limit`)."""
    Ad, Bp, Bn = joint_discrete(Jp, b, k, f_mode, zeta, t_amp, T, delay)
    f = (np.arange(n_freq) + 0.5) / n_freq * (0.5 / T)
    f = f[f >= f_cut]
    z = np.exp(2j * math.pi * f * T)
    eye = np.eye(5)
    X_u = np.stack([np.linalg.solve(zz * eye - Ad, Bn + Bp / zz) for zz in z])  # state per unit command
    D = (1 - 1 / z) / T  # the difference over one period
    K = Jc * kv * D
    U = -K / (1 + K * X_u[:, 0])  # command per unit e
    X = X_u * U[:, None]
    c = link_torque_row(f_mode, t_amp)
    tau_link = X @ c if c.any() else U
    psd = quantum**2 / 12 * 2 * T  # one-sided, per Hz
    df = 0.5 / T / n_freq

    def rms(H: np.ndarray) -> float:
        return math.sqrt(float(np.sum(np.abs(H) ** 2)) * psd * df)

    return {"q": rms(X[:, 0]), "link_torque": rms(tau_link), "command": rms(U), "noise": rms(D)}


def kv_for_link_torque(target: float, Jp: float, Jc: float, b: float, k: float, f_mode: float, zeta: float,
                       t_amp: float, quantum: float, T: float, delay: float, f_cut: float,
                       kv_max: float) -> float:
    """The kv at which the link-torque ripple above f_cut reaches `target` (N m RMS), below kv_max
    (the stability limit); inf if it does not."""
    def ripple(kv: float) -> float:
        return noise_rms(Jp, Jc, b, k, f_mode, zeta, t_amp, kv, quantum, T, delay, f_cut, 600)["link_torque"]

    lo, hi = 0.1, 0.999 * kv_max
    if ripple(hi) < target:
        return math.inf
    for _ in range(40):
        mid = math.sqrt(lo * hi)
        lo, hi = (mid, hi) if ripple(mid) < target else (lo, mid)
    return hi
