"""cyclictest beside the realtime run: its wake-up latency, at the supervisor's scheduling, over the run phase.

Started just before `hil run` and stopped once it exits; `cyclictest -v` prints every wake-up, each line
dated as read, so that the run phase can be cut out of them. The bench never installs it.
"""

from __future__ import annotations

import os
import re
import shutil
import signal
import subprocess
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

CYCLICTEST_MAX_S = 150.0  # cyclictest's own -D bound, in case the bench dies before stopping it
MIN_WINDOW_SAMPLES = 100  # fewer cyclictest samples in the run phase than this: use them all
_SAMPLE = re.compile(r"^\s*(\d+):\s*(\d+):\s*(\d+)\s*$")  # -v: thread:cycle:latency_us


@dataclass
class CyclicResult:
    """cyclictest's wake-ups (one thread): cycle number, latency in µs, and when each happened."""

    cycles: list[int] = field(default_factory=list)
    latency_us: list[int] = field(default_factory=list)
    t_base: float | None = None  # CLOCK_MONOTONIC time of cycle 0's nominal wake-up (estimated)
    interval_s: float = 0.002
    cmd: list[str] = field(default_factory=list)

    @property
    def n(self) -> int:
        return len(self.latency_us)

    def times(self) -> list[float]:
        assert self.t_base is not None
        return [self.t_base + c * self.interval_s for c in self.cycles]

    def window(self, t0: float | None, t1: float | None) -> list[int]:
        """The latencies of the wake-ups between t0 and t1 (CLOCK_MONOTONIC); all without a window."""
        if t0 is None or t1 is None or self.t_base is None:
            return list(self.latency_us)
        return [lat for t, lat in zip(self.times(), self.latency_us, strict=True) if t0 <= t <= t1]


def parse_cyclictest(lines: list[tuple[float, str]], interval_s: float) -> CyclicResult:
    """`cyclictest -v` output, each line with the CLOCK_MONOTONIC time it was read.

    Cycle c was due at t_base + c * interval (absolute timer); the line comes out later (cyclictest
    prints every few ms, and we read after it), so the earliest `read - c * interval` over all lines
    is the closest estimate of t_base, to within a few ms: enough to cut out a run phase of seconds.
    """
    res = CyclicResult(interval_s=interval_s)
    base = None
    for t_read, line in lines:
        m = _SAMPLE.match(line)
        if not m or m.group(1) != "0":
            continue
        c, lat = int(m.group(2)), int(m.group(3))
        res.cycles.append(c)
        res.latency_us.append(lat)
        est = t_read - c * interval_s
        base = est if base is None else min(base, est)
    res.t_base = base
    return res


class Cyclictest:
    """cyclictest beside a run: started just before it, stopped (SIGINT) once it is over."""

    def __init__(self, exe: str, period_s: float, fifo_prio: int | None, out: Path, cpu: int | None = None) -> None:
        self.period_s = period_s
        self.out = out
        self.cmd = [exe, "-q", "-m", "-v", "-u", "--default-system", "-t", "1", "-i", str(round(period_s * 1e6)),
                    "-D", f"{CYCLICTEST_MAX_S:g}"]
        if fifo_prio:
            self.cmd += ["-p", str(fifo_prio)]  # SCHED_FIFO at this priority; without -p, SCHED_OTHER
        if cpu is not None:
            self.cmd += ["-a", str(cpu)]  # on the supervisor's CPU, as pinned
        self.lines: list[tuple[float, str]] = []
        self.proc: subprocess.Popen | None = None
        self.thread: threading.Thread | None = None

    def start(self) -> None:
        self.proc = subprocess.Popen(self.cmd, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                                     stderr=subprocess.STDOUT, text=True, bufsize=1)
        self.thread = threading.Thread(target=self._read, name="cyclictest-reader", daemon=True)
        self.thread.start()

    def _read(self) -> None:
        assert self.proc is not None and self.proc.stdout is not None
        for line in self.proc.stdout:
            self.lines.append((time.monotonic(), line.rstrip("\n")))

    def stop(self) -> tuple[CyclicResult | None, str]:
        """(result, "ok") or (None, why not)."""
        proc = self.proc
        if proc is None:
            return None, "not started"
        early = proc.poll()
        if early is None:
            proc.send_signal(signal.SIGINT)
            try:
                proc.wait(5.0)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        if self.thread is not None:
            self.thread.join(5.0)
        self.out.write_text(" ".join(self.cmd) + "\n" + "\n".join(f"{t:.6f} {s}" for t, s in self.lines) + "\n")
        res = parse_cyclictest(self.lines, self.period_s)
        res.cmd = self.cmd
        if res.n == 0:
            text = [s for _, s in self.lines if s.strip()]
            status = f"exited {early}" if early is not None else "no wake-ups"
            return None, f"cyclictest {status}: {text[-1] if text else 'no output'}"
        return res, "ok"


def find_cyclictest() -> tuple[str | None, str]:
    exe = shutil.which("cyclictest")
    if exe:
        return exe, exe
    return None, "cyclictest missing (Debian rt-tests: scripts/setup --test installs it); no figure"


def cyclictest_policy(cfg) -> dict:
    """The scheduling the supervisor will get in realtime, for cyclictest to run at the same."""
    from hil.stack.processes import by_name
    from hil.stack.sched import lane_cpu, wants_fifo

    sup = by_name("supervisor")
    rt = cfg.with_overrides(run={"mode": "realtime"})
    fifo = wants_fifo(rt, sup) and _can_fifo()
    got: dict = {"policy": "SCHED_FIFO", "priority": sup.priority} if fifo else {"policy": "SCHED_OTHER", "nice": 0}
    pin = rt.timing.pin_cpus
    cpu = lane_cpu(sup.cpu_lane) if pin is True or (pin == "auto" and fifo) else None
    return got if cpu is None else {**got, "cpu": cpu}


def _can_fifo() -> bool:
    """Whether this process may make SCHED_FIFO processes (root or CAP_SYS_NICE), without changing its own."""
    if os.geteuid() == 0:
        return True
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("CapEff:"):
                return bool(int(line.split()[1], 16) & (1 << 23))  # CAP_SYS_NICE
    except (OSError, ValueError):
        pass
    return False
