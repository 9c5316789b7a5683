"""`babble` (a node flooding a high-priority frame) and `bitrate` (the control bus slowed).

Both act on the CAN timing model of the control bus (`hil.bus.timeline`), lockstep's virtual
timeline: they delay the TORQUE_CMD, the joint controllers judge it against their deadline, apply
their miss policy and announce the miss (EMCY), exactly as the emulated bus would make them. The UDP
bus of the realtime mode has no bandwidth to take, so there they have no effect (said in the record).
"""

from __future__ import annotations

import numpy as np

from hil.bus.codec import Codec
from hil.bus.timeline import Babble, SlowBus
from hil.config import BabbleFault, BitrateFault, RunConfig

KINDS = ("babble", "bitrate")
DEFAULT_BABBLE_ID = 0x001  # above every frame of the DBC in arbitration


def check(i: int, f: BabbleFault | BitrateFault, cfg: RunConfig, codec: Codec, n_cycles: int) -> None:
    if isinstance(f, BabbleFault) and f.frame is not None:
        from hil.faults.frame_names import check_frame_name

        check_frame_name(f"faults.{i}.frame", f.frame, codec)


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


def record(f: BabbleFault | BitrateFault, cfg: RunConfig, arrays: dict[str, np.ndarray], rec: dict) -> None:
    """The deadline misses in the fault's window; the first one is its detection."""
    n = int(arrays["q_d"].shape[0])
    miss = arrays.get("miss")
    rows = miss.any(axis=1) if miss is not None else np.zeros(n, dtype=bool)
    first, last = rec["first_cycle"], rec["last_cycle"]
    hit = np.flatnonzero(rows[first:last + 1])
    rec["acts_on"] = "the control bus's timing model (lockstep)"
    rec["misses"] = int(hit.size)
    if hit.size:
        rec["detected_cycle"] = int(first + hit[0])
        rec["detected_by"] = "joint controllers' deadline (EMCY 'deadline missed')"
    if cfg.run.mode == "realtime":
        rec["injected"] = False
        rec["acts_on"] = "nothing in realtime: the UDP bus has no bandwidth to take"
