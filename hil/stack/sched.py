"""Scheduling of one stack process, from its row of the process table.

Every run uses SCHED_FIFO by default where the OS permits it (`timing.sched_fifo =
"auto"`): as root, or with CAP_SYS_NICE. Where it is refused the process stays
SCHED_OTHER and says so; the summary's `scheduling` shows what each got. Realtime
needs it to hold its deadlines. Lockstep's results do not depend on speed, but its
speed does: with the receivers below their senders each node reads a cycle's frames
in fewer wake-ups, and other load on the machine cannot stall it (measured here:
2.1x real time steadily against 0.6-1.9x under SCHED_OTHER beside other jobs).
`timing.sched_fifo = false` keeps everything SCHED_OTHER.
"""

from __future__ import annotations

import os
import struct

from hil.config import RunConfig
from hil.stack.processes import Process


def wants_fifo(cfg: RunConfig, proc: Process) -> bool:
    return proc.priority > 0 and cfg.timing.sched_fifo is not False


def apply_scheduling(cfg: RunConfig, proc: Process) -> dict:
    """Set this process's scheduling; returns what it got, for the record."""
    if proc.nice:
        try:
            os.nice(proc.nice)
        except OSError:
            pass
    got: dict = {"policy": "SCHED_OTHER", "nice": os.nice(0)}
    if not wants_fifo(cfg, proc):
        return got
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(proc.priority))
    except (OSError, AttributeError) as exc:
        got["fifo_refused"] = str(exc)
        return got
    return {"policy": "SCHED_FIFO", "priority": proc.priority}


DMA_LATENCY = "/dev/cpu_dma_latency"


class IdlePoll:
    """Realtime: the run's CPUs kept out of deep idle (`timing.idle_poll`). Writing 0 to
    /dev/cpu_dma_latency is a PM QoS request that holds while the file stays open: idle CPUs then
    poll, and a node woken by a frame does not first wait for its CPU to leave a halt (on this VM the
    difference is most of a wake-up's cost, measured-here.md). The request ends with the launcher."""

    def __init__(self, cfg: RunConfig, path: str = DMA_LATENCY) -> None:
        self.fd: int | None = None
        self.record: dict = {"requested": cfg.run.mode == "realtime" and cfg.timing.idle_poll is not False,
                             "held": False, "why": None}
        if not self.record["requested"]:
            self.record["why"] = "lockstep" if cfg.run.mode != "realtime" else "timing.idle_poll = false"
            return
        try:
            self.fd = os.open(path, os.O_WRONLY)
            os.write(self.fd, struct.pack("i", 0))
        except OSError as exc:
            self.close()
            self.record["why"] = f"{path}: {exc.strerror or exc}"
            return
        self.record["held"] = True

    def close(self) -> None:
        if self.fd is not None:
            os.close(self.fd)
            self.fd = None
