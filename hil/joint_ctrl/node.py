"""One TMS-320 joint controller: encoder in, u_i computed, DAC code out.

Each cycle k needs three inputs, in any order: SYNC(k), its setpoint for k (sent a
cycle ahead) and its encoder count for k. It then estimates velocity from the
encoder difference, computes u_i and either applies J u itself (IJC) or sends its
state to the dynamics coprocessor and waits for the torque (CT, RCT). A torque that
misses the deadline is replaced by the configured miss policy.
"""

from __future__ import annotations

import math
import time

import numpy as np

from hil.arm.drive import count_difference, dac_code, encoder_angle
from hil.arm.model import ArmModel
from hil.bus.codec import Codec
from hil.config import RunConfig
from hil.control.laws import commanded_acceleration, parse_scheme
from hil.node import NEVER, Frame, NodeBase, unwrap16

EMCY_NONE, EMCY_DEADLINE_MISS, EMCY_SAFE_STATE = 0, 1, 2
MAILBOX_RETRY_S = 0.0002
_new_tuple = tuple.__new__  # a frame from its values in the DBC's order, as namedtuple's _make does


class JointCtrl(NodeBase):
    def __init__(self, cfg: RunConfig, arm: ArmModel, joint: int, n_cycles: int, codec: Codec) -> None:
        super().__init__(f"joint_{joint}", n_cycles, codec)
        j = self.j = joint - 1
        self.scheme = parse_scheme(cfg.run.scheme)
        self.realtime = cfg.run.mode == "realtime"
        self.T = cfg.run.period_s
        self.kp = float(cfg.controller.kp[j] if cfg.controller.kp else arm.kp[j])
        self.kv = float(cfg.controller.kv[j] if cfg.controller.kv else arm.kv[j])
        self.J = float(arm.J[j])
        self.cpr = int(arm.encoder_counts[j])
        self.fs = float(arm.dac_full_scale[j])
        self.bits = int(arm.dac_bits[j])
        self.quantize = cfg.sim.wire == "dbc"
        self.policy = cfg.controller.miss_policy
        self.hb_every = cfg.timing.heartbeat_cycles
        self.deadline_s = cfg.timing.deadline_us * 1e-6
        fc = cfg.controller.velocity_filter_hz
        self.alpha = math.exp(-2 * math.pi * fc * self.T) if fc > 0 else 0.0
        sfx = f"_J{joint}"
        self.handlers = {
            "SYNC": self.on_sync,
            "RUN_CONTROL": self.on_run_control,
            "TORQUE_CMD": self.on_torque,
            "SETPOINT" + sfx: self.on_setpoint,
            "ENCODER" + sfx: self.on_encoder,
        }
        # Setpoints come a cycle ahead, from the supervisor that sends SYNC: they wait in a mailbox
        # and are read when SYNC wakes the controller. So does the encoder count in realtime (it is
        # needed only at SYNC); in lockstep the count wakes it, since it may come after SYNC.
        self.mailbox = frozenset({"SETPOINT" + sfx, *(("ENCODER" + sfx,) if self.realtime else ())})
        self.polls_on = frozenset({"SYNC"})  # what waits there is needed at SYNC only
        self._State, self._Dac = codec.frame("JOINT_STATE" + sfx), codec.frame("DAC" + sfx)
        # Built positionally on the 2 ms path (no keyword parsing), so the layout is checked once here.
        if self._State._fields != ("cycle", "enc_count", "qd_est", "u") or self._Dac._fields != ("cycle", "code"):
            raise ValueError(f"JOINT_STATE/DAC in the DBC have signals {self._State._fields}/{self._Dac._fields}")
        self.code_field = f"tau_code_{joint}"
        # Setpoints arrive a cycle ahead: keep a small ring indexed by cycle (Python floats: no
        # numpy scalars on the 2 ms path).
        self.sp = [(0.0, 0.0, 0.0)] * 4
        self.sp_cycle = [-1] * 4
        self.enc = 0.0
        self.enc_cycle = -1
        self.prev_enc: float | None = None
        self.prev_enc_cycle = -1
        self.qd_est = 0.0
        self.sync_cycle = -1
        self.sync_time = 0.0
        self.cycle = -1  # cycle computed last
        self.waiting = False  # state sent, torque not yet applied
        self.retry_due = NEVER  # lockstep: when to look for a late setpoint again
        self.deferred_sync: tuple[int, float] | None = None
        self.streak = 0  # consecutive cycles missed
        self.watchdog = cfg.safety.watchdog_cycles
        self.safe_kind = cfg.safety.safe_state
        self.safe = False  # latched once the watchdog fired
        self.safe_cycle = -1
        self.q_hold = 0.0
        self.u = 0.0
        self.last_code = 0.0
        n = n_cycles
        self.tr = {
            "enc": np.full(n, np.nan),
            "q": np.full(n, np.nan),
            "qd_est": np.full(n, np.nan),
            "u": np.full(n, np.nan),
            "code": np.full(n, np.nan),
            "miss": np.zeros(n, dtype=np.int8),
            "safe": np.zeros(n, dtype=np.int8),
        }

    # -- frames -------------------------------------------------------------
    def on_encoder(self, f: Frame, now: float) -> list[Frame]:
        self.enc = float(f.count)
        self.enc_cycle = unwrap16(f.cycle, max(self.sync_cycle, 0))
        return self._try_compute(now)

    def on_setpoint(self, f: Frame, now: float) -> list[Frame]:
        k = unwrap16(f.cycle, max(self.sync_cycle, 0))
        self.sp[k & 3] = (f.q_d, f.qd_d, f.qdd_d)
        self.sp_cycle[k & 3] = k
        return self._try_compute(now)

    def on_sync(self, f: Frame, now: float) -> list[Frame]:
        k = f.cycle
        if self.waiting:
            if not self.realtime:
                # Lockstep: frames of different senders may be delivered out of order
                # (SYNC(k+1) overtaking TORQUE(k)); take this SYNC once the torque is in.
                self.deferred_sync = (k, now)
                return []
            out = self._apply_miss(self.cycle)  # realtime: the deadline passed long ago
        else:
            out = []
        return out + self._on_sync(k, now)

    def on_torque(self, f: Frame, now: float) -> list[Frame]:
        out = self._on_torque(f, now)
        if self.deferred_sync is not None and not self.waiting:
            k, t = self.deferred_sync
            self.deferred_sync = None
            out += self._on_sync(k, t)
        return out

    def _on_sync(self, k: int, now: float) -> list[Frame]:
        self.sync_cycle, self.sync_time = k, now
        return self._try_compute(now) + self.periodic_heartbeat(k)

    def cycle_timer(self) -> float:
        """Realtime: the torque's deadline, while it is awaited. Lockstep: a look into the setpoint
        mailbox again, while SYNC and the count are in but the setpoint is not (frames of two groups
        are not ordered strictly: the kernel may deliver a setpoint after the next SYNC)."""
        if self.realtime:
            return self.sync_time + self.deadline_s if self.waiting else NEVER
        return self.retry_due

    def on_cycle_timer(self, now: float) -> list[Frame]:
        if self.realtime:
            if self.waiting and now - self.sync_time >= self.deadline_s:
                return self._apply_miss(self.cycle)
            return []
        self.retry_due = NEVER  # the shell has just read the mailboxes
        return self._try_compute(now)

    def boot(self) -> list[Frame]:
        # Ready only once an encoder reading has come in; the shell calls boot() again.
        if self.enc_cycle < 0:
            return []
        return super().boot()

    # -- the cycle ------------------------------------------------------------
    def _try_compute(self, now: float) -> list[Frame]:
        k = self.sync_cycle
        if k < 0 or k == self.cycle or self.state != "RUN":
            return []
        if self.enc_cycle != k and not self.realtime:
            return []  # lockstep: wait for this cycle's encoder
        r = k & 3
        if self.sp_cycle[r] != k and not self.realtime:
            self.retry_due = now + MAILBOX_RETRY_S
            return []
        t0 = time.perf_counter()
        fresh = self.enc_cycle == k
        if not fresh:
            self.timing.late_frames += 1  # realtime: computing on a stale count
        if self.sp_cycle[r] == k:
            q_d, qd_d, qdd_d = self.sp[r]
        else:
            # Realtime, setpoint late: the newest one there is (the ring holds four cycles).
            q_d, qd_d, qdd_d = self.sp[self.sp_cycle.index(max(self.sp_cycle))]
        q = encoder_angle(self.enc, self.cpr)
        if fresh:
            if self.prev_enc is None:
                raw = 0.0
            else:
                # Counts since the last fresh reading, over the cycles between them.
                dk = max(k - self.prev_enc_cycle, 1)
                raw = count_difference(self.enc, self.prev_enc, self.cpr) * (2 * math.pi / self.cpr) / (dk * self.T)
            self.prev_enc, self.prev_enc_cycle = self.enc, k
            self.qd_est = self.alpha * self.qd_est + (1.0 - self.alpha) * raw
        # A stale count keeps the last velocity estimate rather than reading as a standstill.
        self.u = float(commanded_acceleration(self.scheme.i, self.kp, self.kv, q_d, qd_d, qdd_d, q, self.qd_est))
        self.cycle = k
        if k < self.n_cycles:
            tr = self.tr
            tr["enc"][k], tr["q"][k], tr["qd_est"][k], tr["u"][k] = self.enc, q, self.qd_est, self.u
        out: list[Frame] = [_new_tuple(self._State, (k & 0xFFFF, self.enc, self.qd_est, self.u))]
        if self.safe:
            out.append(self._write_dac(k, self._safe_code(q)))
        elif self.scheme.uses_dynamics:
            self.waiting = True
        else:
            out.append(self._write_dac(k, self._ijc_code()))
        self.timing.record(k, (now - self.sync_time) * 1e6, (time.perf_counter() - t0) * 1e6)
        return out

    def _ijc_code(self) -> float:
        return dac_code(self.J * self.u, self.fs, self.bits, self.quantize)

    def _write_dac(self, k: int, code: float) -> Frame:
        self.last_code = code
        if 0 <= k < self.n_cycles:
            self.tr["code"][k] = code
        return _new_tuple(self._Dac, (k & 0xFFFF, code))

    def _on_torque(self, f: Frame, now: float) -> list[Frame]:
        k = unwrap16(f.cycle, max(self.cycle, 0))
        if self.safe:
            return []  # latched in its safe state: the coprocessor's torques are not used any more
        if not self.waiting or k != self.cycle:
            self.timing.late_frames += 1  # after its deadline was handled, or for another cycle
            return []
        # Lockstep judges on the virtual timeline the dynamics node computed;
        # realtime on this controller's own clock.
        late = (now - self.sync_time > self.deadline_s) if self.realtime else (
            f.t_done_us > self.deadline_s * 1e6
        )
        if late:
            return self._apply_miss(k)
        self.waiting = False
        out = [self._write_dac(k, float(getattr(f, self.code_field)))]
        if self.streak:
            # CANopen style: the error is announced when it starts and reset when it ends
            # (code 0, `info` the streak's length), not once per cycle, which would load the
            # bus most exactly when it is already late.
            out.append(self.emcy(EMCY_NONE, k, self.j + 1, min(self.streak, 255)))
            self.streak = 0
        return out

    def _apply_miss(self, k: int) -> list[Frame]:
        self.waiting = False
        self.timing.misses += 1
        self.timing.policy[self.policy] += 1
        if 0 <= k < self.n_cycles:
            self.tr["miss"][k] = 1
        if self.policy == "hold":
            code = self.last_code
        elif self.policy == "ijc":
            code = self._ijc_code()
        else:
            code = 0.0
        self.streak += 1
        if self.streak >= self.watchdog and not self.safe:
            # The watchdog: no valid torque for too long. From now on the controller writes its
            # safe state itself, whatever the coprocessor sends, and says so once.
            self.safe, self.safe_cycle = True, k
            self.q_hold = encoder_angle(self.enc, self.cpr)
            out = [self._write_dac(k, self._safe_code(self.q_hold)),
                   self.emcy(EMCY_SAFE_STATE, k, self.j + 1, min(self.streak, 255))]
        else:
            out = [self._write_dac(k, code)]
        if self.streak == 1:
            out.append(self.emcy(EMCY_DEADLINE_MISS, k, self.j + 1))
        return out

    def _safe_code(self, q: float) -> float:
        """The safe state's DAC code: none, or a PD holding where the watchdog found the joint."""
        if self.safe_kind == "zero":
            return 0.0
        return dac_code(self.J * (self.kp * (self.q_hold - q) - self.kv * self.qd_est), self.fs, self.bits,
                        self.quantize)

    def traces(self) -> dict[str, np.ndarray]:
        if self.safe_cycle >= 0:
            self.tr["safe"][self.safe_cycle:self.cycle + 1] = 1
        return {f"{key}_j{self.j + 1}": v for key, v in self.tr.items()}

    def report(self) -> dict:
        return {"safe_state_cycle": self.safe_cycle if self.safe else None}
