"""Faults from the run config (`[[faults]]`): where each kind plugs in, and the record of what it did.

Each kind is applied where the real fault would act. Today:

* `babble` (a node flooding a high-priority frame) and `bitrate` (the control bus slowed) act on
  the CAN timing model of the control bus (`hil.bus.timeline`), lockstep's virtual timeline: they
  delay the TORQUE_CMD, the joint controllers judge it against their deadline, apply their miss
  policy and announce the miss (EMCY), exactly as the emulated bus would make them. The UDP bus of
  the realtime mode has no bandwidth to take, so there they have no effect (said in the record).

Every fault's window is in cycles (`at_s` / `duration_s` are converted with the period), so a
lockstep run is a pure function of (config, seed), the stack equals `hil simulate`, and the record
gives each fault's first detection and its latency in cycles.
"""

from __future__ import annotations

import numpy as np

from hil.bus.codec import Codec, FrameError
from hil.bus.timeline import Babble, SlowBus
from hil.config import BabbleFault, BitrateFault, RunConfig
from hil.errors import ConfigError

DEFAULT_BABBLE_ID = 0x001  # above every frame of the DBC in arbitration


def check_faults(cfg: RunConfig, codec: Codec, n_cycles: int) -> None:
    """What the config's types cannot check: frame names against the DBC, windows inside the run."""
    for i, f in enumerate(cfg.faults):
        key = f"faults.{i}"
        if isinstance(f, BabbleFault) and f.frame is not None:
            try:
                codec.frame_id(f.frame)
            except FrameError:
                raise ConfigError(f"{key}.frame", f"unknown frame {f.frame!r}; known: the DBC's "
                                                  f"({', '.join(codec.names()[:6])}, ...)") from None
        first, _ = f.window(cfg.run.period_s, n_cycles)
        if first >= n_cycles:
            raise ConfigError(f"{key}.{'at_s' if f.at_s is not None else 'at_cycle'}",
                              f"starts at cycle {first}, after the run's last ({n_cycles - 1})")


def timeline_faults(cfg: RunConfig, codec: Codec, n_cycles: int) -> tuple[tuple[Babble, ...], tuple[SlowBus, ...]]:
    """The faults that act on the control bus's timing model."""
    babble, slow = [], []
    for i, f in enumerate(cfg.faults):
        first, last = f.window(cfg.run.period_s, n_cycles)
        if isinstance(f, BabbleFault):
            can_id = codec.frame_id(f.frame) if f.frame else (f.can_id if f.can_id is not None else DEFAULT_BABBLE_ID)
            babble.append(Babble(first, last, can_id, f.n_bytes, f.every_us, probability=f.probability,
                                 seed=cfg.run.seed, stream=100 + i))
        elif isinstance(f, BitrateFault):
            slow.append(SlowBus(first, last, float(f.bitrate), float(f.data_bitrate or f.bitrate),
                                probability=f.probability, seed=cfg.run.seed, stream=100 + i))
    return tuple(babble), tuple(slow)


def fault_record(cfg: RunConfig, arrays: dict[str, np.ndarray]) -> list[dict]:
    """Each fault: its window, what it did (deadline misses in it), when it was first detected."""
    n = int(arrays["q_d"].shape[0])
    miss = arrays.get("miss")
    rows = miss.any(axis=1) if miss is not None else np.zeros(n, dtype=bool)
    ran = int(np.isfinite(arrays["u"]).any(axis=1).sum()) if "u" in arrays else n
    safe = arrays.get("safe")
    safe_at = {}
    if safe is not None:
        for j in range(safe.shape[1]):
            hit = np.flatnonzero(safe[:, j])
            if hit.size:
                safe_at[f"joint_{j + 1}"] = int(hit[0])
    out = []
    for i, f in enumerate(cfg.faults):
        first, last = f.window(cfg.run.period_s, n)
        hit = np.flatnonzero(rows[first:last + 1])
        detected = int(first + hit[0]) if hit.size else None
        rec = {"index": i, "kind": f.kind, "first_cycle": first, "last_cycle": last,
               "t_s": first * cfg.run.period_s, "injected": True,
               "acts_on": "the control bus's timing model (lockstep)",
               "misses": int(hit.size), "detected_cycle": detected,
               "detection_latency_cycles": None if detected is None else detected - first,
               "detected_by": "joint controllers' deadline (EMCY 'deadline missed')" if detected is not None else None}
        # The reactions: joint controllers latched in their safe state (watchdog), and the run's end.
        rec["safe_state_cycle"] = {jn: c for jn, c in safe_at.items() if c >= first} or None
        rec["stopped_at_cycle"] = ran - 1 if ran < n and ran - 1 >= first else None
        if cfg.run.mode == "realtime":
            rec["injected"] = False
            rec["acts_on"] = "nothing in realtime: the UDP bus has no bandwidth to take"
        out.append(rec)
    return out
