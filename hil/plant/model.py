"""The plant as an object: the true arm, its state, DAC in and encoder out."""

from __future__ import annotations

import numpy as np

from hil.arm.drive import dac_torque, encoder_count
from hil.arm.model import ArmModel
from hil.config import PlantSection
from hil.plant import physics
from hil.plant.noise import gaussian


def true_arm(nominal: ArmModel, cfg: PlantSection) -> ArmModel:
    """The arm the plant simulates: the controller's model with the configured errors."""
    me = np.asarray(cfg.mass_error)
    ie = np.asarray(cfg.inertia_error)
    mass = nominal.mass * (1.0 + me)
    inertia = nominal.inertia * (1.0 + ie)[:, None, None]
    com = nominal.com.copy()
    if cfg.payload_kg > 0:
        # A point mass on the last link, merged by the parallel-axis theorem.
        mp, cp = cfg.payload_kg, np.asarray(cfg.payload_com_m)
        m6, c6 = mass[-1], com[-1]
        c = (m6 * c6 + mp * cp) / (m6 + mp)
        I = inertia[-1].copy()
        for m, x in ((m6, c6 - c), (mp, cp - c)):
            I += m * (x @ x * np.eye(3) - np.outer(x, x))
        mass = mass.copy()
        mass[-1] = m6 + mp
        com[-1] = c
        inertia = inertia.copy()
        inertia[-1] = I
    return nominal.replace(mass=mass, inertia=inertia, com=com)


class Plant:
    """Integrates the true arm over each period; reads DAC codes, gives encoder counts."""

    def __init__(self, nominal: ArmModel, cfg: PlantSection, period: float, seed: int = 0) -> None:
        self.arm = true_arm(nominal, cfg)
        self.cfg = cfg
        self.period = period
        n = self.n = nominal.n
        self.x = np.zeros(5 * n)
        self.prm = np.zeros((physics.N_PARAMS, n))
        self.prm[physics.PB] = cfg.viscous_nms
        self.prm[physics.PC] = cfg.coulomb_nm
        self.prm[physics.PEPS] = cfg.coulomb_smoothing_rad_s
        self.prm[physics.PW] = 2.0 * np.pi * np.asarray(cfg.mode_hz)
        self.prm[physics.PZ] = cfg.mode_damping
        for j in cfg.locked_joints:
            self.prm[physics.PLOCK, j - 1] = 1.0
        self.ws = self.arm.workspace()
        self.S = np.zeros((6, 5 * n))
        self.tau_cmd = np.zeros(n)
        # The codes computed from cycle k's encoder sample reach the amplifiers dac_delay_s after it (the
        # controllers' compute time, latched at one instant of the cycle whatever the scheme): until then
        # the amplifiers hold cycle k-1's. Whole substeps (RunConfig checks it).
        self._delay = round(cfg.dac_delay_s * cfg.substeps / period)
        self._tau_prev = np.zeros(n)
        self.seed = seed
        # Python numbers: the per-frame conversions must not make numpy scalars.
        self._fs = [float(x) for x in nominal.dac_full_scale]
        self._bits = [int(x) for x in nominal.dac_bits]
        self._lim = [float(x) for x in nominal.torque_limit]
        self._cpr = [int(x) for x in nominal.encoder_counts]
        # Load the compiled integrator now (on a copy of the state), not in the first cycle.
        x0 = self.x.copy()
        self.step()
        self.x[:] = x0

    @property
    def q(self) -> np.ndarray:
        return self.x[: self.n]

    @property
    def qd(self) -> np.ndarray:
        return self.x[self.n : 2 * self.n]

    @property
    def applied_torque(self) -> np.ndarray:
        """Torque reaching the links now (after lag and mode)."""
        n = self.n
        ta = self.x[2 * n : 3 * n] if self.cfg.amp_time_constant_s > 0 else self.tau_cmd
        return np.where(self.prm[physics.PW] > 0, self.x[3 * n : 4 * n], ta)

    def set_dac(self, j: int, code: float) -> None:
        """The amplifier's torque for a DAC code, clipped at its current limit."""
        tau = dac_torque(code, self._fs[j], self._bits[j])
        lim = self._lim[j]
        self.tau_cmd[j] = min(max(tau, -lim), lim)

    def step(self) -> None:
        d, n_sub = self._delay, self.cfg.substeps
        P, W, D, t_amp = self.arm.P, self.ws.W, self.ws.D, self.cfg.amp_time_constant_s
        if d == 0:
            physics.step_k(P, W, D, self.x, self.tau_cmd, self.prm, t_amp, self.period, n_sub, self.S)
            return
        h = self.period / n_sub
        physics.step_k(P, W, D, self.x, self._tau_prev, self.prm, t_amp, h * d, d, self.S)
        physics.step_k(P, W, D, self.x, self.tau_cmd, self.prm, t_amp, h * (n_sub - d), n_sub - d, self.S)
        self._tau_prev[:] = self.tau_cmd

    def encoder(self, j: int, cycle: int = 0) -> float:
        """Joint j's count as published for `cycle`; its noise is a function of (seed, cycle, joint)."""
        q = float(self.x[j])
        if self.cfg.encoder_noise_counts > 0:
            q += gaussian(self.seed, cycle, j) * self.cfg.encoder_noise_counts * 2 * np.pi / self._cpr[j]
        return encoder_count(q, self._cpr[j], self.cfg.encoder_quantization)
