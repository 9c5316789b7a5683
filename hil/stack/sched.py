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
