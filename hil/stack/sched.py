"""Scheduling of one stack process, from its row of the process table.

Realtime runs SCHED_FIFO by default where the OS permits it (`timing.sched_fifo =
"auto"`): as root, or with CAP_SYS_NICE. Where it is refused the process stays
SCHED_OTHER and says so; the summary's node table shows what each got. Lockstep
needs no realtime scheduling (its results do not depend on speed) and runs
SCHED_OTHER unless `timing.sched_fifo = true` asks for FIFO there too.
"""

from __future__ import annotations

import os

from hil.config import RunConfig
from hil.stack.processes import Process


def wants_fifo(cfg: RunConfig, proc: Process) -> bool:
    mode = cfg.timing.sched_fifo
    if proc.priority <= 0 or mode is False:
        return False
    return mode is True or cfg.run.mode == "realtime"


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
