"""The plant process: the arm's physics behind the DAC/encoder wiring.

It waits for the six DAC codes of cycle k, holds them over the period, integrates
the true arm and publishes the six encoder counts of cycle k + 1.
"""

from __future__ import annotations

import time

import numpy as np

from hil.arm.model import ArmModel
from hil.bus.codec import Codec
from hil.config import RunConfig
from hil.faults.nodes import node_plan
from hil.faults.sensors import EMCY_SATURATION, SAT_CLEAR_CYCLES, SensorFaults
from hil.node import Frame, NodeBase, new_frame, unwrap16
from hil.plant.model import Plant


class PlantNode(NodeBase):
    def __init__(self, cfg: RunConfig, arm: ArmModel, n_cycles: int, codec: Codec) -> None:
        super().__init__("plant", n_cycles, codec)
        n = self.n = arm.n
        self.plant = Plant(arm, cfg.plant, cfg.run.period_s, seed=cfg.run.seed,
                           faults=SensorFaults(cfg, n_cycles, n) if cfg.faults else None)
        self.names = [f"DAC_J{j}" for j in range(1, n + 1)]
        self.index = {nm: j for j, nm in enumerate(self.names)}
        self.handlers = {"RUN_CONTROL": self.on_run_control, **dict.fromkeys(self.names, self.on_dac)}
        self.bursts = frozenset(self.names)
        self._Encoder = [codec.frame(f"ENCODER_J{j}") for j in range(1, n + 1)]
        # Built positionally every cycle (no keyword parsing), so the layout is checked once here.
        if any(E._fields != ("cycle", "count") for E in self._Encoder):
            raise ValueError(f"ENCODER in the DBC has signals {self._Encoder[0]._fields}, not (cycle, count)")
        self.have = [False] * n  # which DAC codes of `cycle` are in
        self.n_have = 0
        self.cycle = 0  # the cycle whose DAC codes are being collected
        self.hb_every = cfg.timing.heartbeat_cycles
        # Node faults (lockstep plan): a joint controller away writes no DAC code; its DAC holds the
        # last one (a DAC latches its code), and the cycle steps on the others'.
        self.plan = node_plan(cfg, n_cycles)
        self.away = [f"joint_{j}" for j in range(1, n + 1)] if (
            self.plan.any_away and cfg.run.mode == "lockstep") else []
        self.tr = {
            "q_true": np.full((n_cycles + 1, n), np.nan),
            "qd_true": np.full((n_cycles + 1, n), np.nan),
            # The torque reaching each link (the structural mode's output: what the structure carries),
            # sampled: the gain design's detection measures its ripple (hil.experiments.gains).
            "tau_link": np.full((n_cycles + 1, n), np.nan),
            "tau_cmd": np.full((n_cycles, n), np.nan),
            "enc_true": np.full((n_cycles + 1, n), np.nan),
            # Each amplifier's current-limit flag: it clipped the torque of that cycle's code.
            "sat": np.zeros((n_cycles, n), dtype=np.int8),
        }
        self.sat_since = [-1] * n  # the cycle each joint's amplifier started limiting, -1: it is not
        self.sat_last = [-1] * n  # the last cycle it limited
        self._record_state(0)

    def _record_state(self, k: int) -> None:
        if k <= self.n_cycles:
            self.tr["q_true"][k] = self.plant.q
            self.tr["qd_true"][k] = self.plant.qd
            self.plant.applied_torque_into(self.tr["tau_link"][k])

    def _encoders(self, k: int) -> list[Frame]:
        counts = self.plant.encoders(k)
        if k <= self.n_cycles:
            self.tr["enc_true"][k] = counts
        c = k & 0xFFFF
        return [new_frame(E, (c, count)) for E, count in zip(self._Encoder, counts, strict=True)]

    def boot(self) -> list[Frame]:
        # The encoders can be read at any time; publish them until the run starts.
        self.state = "READY"
        return [self.heartbeat(), *self._encoders(0)]

    def on_dac(self, f: Frame, now: float) -> list[Frame]:
        j = self.index[f.NAME]
        k = unwrap16(f.cycle, self.cycle)
        out: list[Frame] = []
        if k > self.cycle:  # a newer cycle started before this one was complete
            self.timing.lost_frames += self.n - self.n_have
            out += self._step(now)
        if k < self.cycle:
            self.timing.late_frames += 1
            return out
        self.plant.set_dac(j, float(f.code), k)
        if not self.have[j]:
            self.have[j] = True
            self.n_have += 1
        if self.n_have == self.n or (self.away and self.n_have == self.n - self._n_away(self.cycle)):
            out += self._step(now)
        return out

    def _n_away(self, k: int) -> int:
        return sum(1 for j, role in enumerate(self.away) if self.plan.away(role, k) and not self.have[j])

    def _step(self, now: float) -> list[Frame]:
        t0 = time.perf_counter()
        k = self.cycle
        if k < self.n_cycles:
            self.tr["tau_cmd"][k] = self.plant.tau_cmd
        self.plant.step(k)
        self.have = [False] * self.n
        self.n_have = 0
        self.cycle = k + 1
        self.last_done = k
        self._record_state(k + 1)
        out = self._encoders(k + 1) + self._saturation(k)
        self.timing.record(k, 0.0, (time.perf_counter() - t0) * 1e6)
        return out + self.periodic_heartbeat(k + 1)

    def _saturation(self, k: int) -> list[Frame]:
        """The amplifiers' current-limit flags of cycle k, on the wiring as EMCY_PLANT (SATURATION, the
        joint), as a drive's status line reaches its joint controller, which reports it on the control
        bus: info 0 when one starts limiting; once it has been clear for SAT_CLEAR_CYCLES, the
        episode's length in cycles, in the frame of its first clear cycle."""
        out: list[Frame] = []
        for j, on in enumerate(self.plant.sat):
            since = self.sat_since[j]
            if on:
                if k < self.n_cycles:
                    self.tr["sat"][k, j] = 1
                self.sat_last[j] = k
                if since < 0:
                    self.sat_since[j] = k
                    out.append(self.emcy(EMCY_SATURATION, k, j + 1, 0))
            elif since >= 0 and k - self.sat_last[j] >= SAT_CLEAR_CYCLES:
                self.sat_since[j] = -1
                end = self.sat_last[j] + 1
                out.append(self.emcy(EMCY_SATURATION, end, j + 1, min(end - since, 255)))
        return out

    def traces(self) -> dict[str, np.ndarray]:
        return dict(self.tr)
