"""Faults from the run config (`[[faults]]`): where each kind plugs in, and the record of what it did.

One module per family of kinds, each saying where its faults act and what detects them:

* `hil.faults.timing`: `babble` and `bitrate`, on the control bus's CAN timing model
  (`hil.bus.timeline`), lockstep's virtual timeline.
* `hil.faults.sensors`: `encoder_noise`, `encoder_glitch`, `encoder_stuck`, `dac_stuck`,
  `amp_saturation`, `payload_change`, in the plant; detected by the joint controllers' encoder
  plausibility checks, the amplifiers' current-limit flags, or only by what they cause.
* `hil.faults.frames`: `drop`, `delay`, `duplicate`, `reorder`, `corrupt`, on the torque path's frames
  where they are sent and received (`hil.bus.frame_faults`).
* `hil.faults.nodes`: `crash`, `hang`, `slow`, `restart`, `bus_off`, by the launcher and the node's
  shell; in lockstep from a plan every node knows (which node is absent in which cycle).

Every fault's window is in cycles (`at_s` / `duration_s` are converted with the period), so a
lockstep run is a pure function of (config, seed), the stack equals `hil simulate`, and the record
gives each fault's first detection and its latency in cycles.

A family module provides, for its kinds, `check(i, fault, cfg, codec, n_cycles)` (what the config's
types cannot check) and `record(fault, cfg, arrays, rec)` (fills in what the fault did and what
detected it); `FAMILIES` maps each kind to its module.
"""

from __future__ import annotations

from types import ModuleType

import numpy as np

from hil.bus.codec import Codec
from hil.config import RunConfig
from hil.errors import ConfigError
from hil.faults import frames, nodes, sensors, timing

# kind -> the module that checks and records it.
FAMILIES: dict[str, ModuleType] = {kind: mod for mod in (timing, sensors, frames, nodes) for kind in mod.KINDS}


def check_faults(cfg: RunConfig, codec: Codec, n_cycles: int) -> None:
    """What the config's types cannot check: frame names against the DBC, windows inside the run."""
    for i, f in enumerate(cfg.faults):
        key = f"faults.{i}"
        FAMILIES[f.kind].check(i, f, cfg, codec, n_cycles)
        first, _ = f.window(cfg.run.period_s, n_cycles)
        if first >= n_cycles:
            raise ConfigError(f"{key}.{'at_s' if f.at_s is not None else 'at_cycle'}",
                              f"starts at cycle {first}, after the run's last ({n_cycles - 1})")


def fault_record(cfg: RunConfig, arrays: dict[str, np.ndarray]) -> list[dict]:
    """Each fault: its window, what it did, when it was first detected and what the run did then."""
    n = int(arrays["q_d"].shape[0])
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
        rec: dict = {"index": i, "kind": f.kind, "first_cycle": first, "last_cycle": last,
                     "t_s": first * cfg.run.period_s, "injected": True, "acts_on": None,
                     "detected_cycle": None, "detection_latency_cycles": None, "detected_by": None}
        FAMILIES[f.kind].record(f, cfg, arrays, rec)
        if rec["detected_cycle"] is not None:
            # From the first cycle the fault acted in (a family says when that was, if after the window's
            # start: a fault with a probability may start late).
            start = rec.get("first_acted_cycle", rec.get("injected_cycle"))
            rec["detection_latency_cycles"] = rec["detected_cycle"] - (first if start is None else start)
        # The reactions: joint controllers latched in their safe state (watchdog), and the run's end.
        rec["safe_state_cycle"] = {jn: c for jn, c in safe_at.items() if c >= first} or None
        rec["stopped_at_cycle"] = ran - 1 if ran < n and ran - 1 >= first else None
        out.append(rec)
    return out
