"""The machine the bench runs on: CPU model, CPU count, kernel, load, and how busy its CPUs are."""

from __future__ import annotations

import os
import platform
import time
from pathlib import Path

from hil.bench.figures import pc_text

BUSY_SAMPLE_S = 1.0


def cpu_times() -> tuple[int, int] | None:
    try:
        with open("/proc/stat") as fh:
            vals = [int(x) for x in fh.readline().split()[1:]]
    except (OSError, ValueError):
        return None
    idle = vals[3] + (vals[4] if len(vals) > 4 else 0)
    return sum(vals), idle


def busy_between(a: tuple[int, int] | None, b: tuple[int, int] | None) -> float | None:
    if a is None or b is None or b[0] <= a[0]:
        return None
    return 1.0 - (b[1] - a[1]) / (b[0] - a[0])


def cpu_busy(seconds: float = BUSY_SAMPLE_S) -> float | None:
    """Fraction of all CPUs busy over the next `seconds` (other jobs on the machine)."""
    a = cpu_times()
    time.sleep(seconds)
    return busy_between(a, cpu_times())


def cpu_model(cpuinfo: str | None = None) -> str:
    if cpuinfo is None:
        try:
            cpuinfo = Path("/proc/cpuinfo").read_text()
        except OSError:
            return platform.processor() or "unknown"
    for line in cpuinfo.splitlines():
        key, _, val = line.partition(":")
        if key.strip() in ("model name", "Model", "cpu model"):
            return " ".join(val.split())
    return platform.processor() or "unknown"


def nproc() -> int:
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


def loadavg() -> list[float] | None:
    try:
        return [round(x, 2) for x in os.getloadavg()]
    except OSError:
        return None


def machine_info(busy_s: float = BUSY_SAMPLE_S) -> dict:
    return {"cpu_model": cpu_model(), "nproc": nproc(), "kernel": platform.release(),
            "python": platform.python_version(), "loadavg_before": loadavg(),
            "cpu_busy_before": cpu_busy(busy_s), "cpu_busy_sample_s": busy_s}


def machine_text(m: dict) -> str:
    la = m.get("loadavg_before")
    busy = m.get("cpu_busy_before")
    return (f"machine: {m['cpu_model']}, nproc {m['nproc']}, kernel {m['kernel']}, python {m['python']}\n"
            f"before the runs: load average {' '.join(f'{x:.2f}' for x in la) if la else 'unknown'} (1/5/15 min), "
            f"CPU busy {pc_text(busy)} of {m['nproc']} CPUs over {m['cpu_busy_sample_s']:g} s "
            f"(other jobs on the machine)")


def la_text(la: list[float] | None) -> str:
    return " ".join(f"{x:.2f}" for x in la) if la else "unknown"
