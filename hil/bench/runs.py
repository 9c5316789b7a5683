"""One `hil run` of the bench, started as a user starts it (a subprocess, on the bench's own ports), and
what it wrote: `StackRun` reads the run phase, the cycles and the failure out of its summary.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from hil.bench.cyclictest import Cyclictest
from hil.bench.figures import pc_text
from hil.bench.machine import busy_between, cpu_times

BENCH_PORTS = {"ctrl": 47010, "wiring": 47011}
RUN_TIMEOUT_S = 30.0  # one `hil run`, launch to exit, before the bench stops it (a healthy one: 5-15 s)
STOP_GRACE_S = 15.0  # after SIGINT, for `hil run` to take its nodes down and write the record


@dataclass
class StackRun:
    """One `hil run` subprocess and what it wrote."""

    mode: str
    out: Path
    t_launch: float = 0.0  # time.monotonic() just before the subprocess started
    t_exit: float = 0.0  # and once it had exited
    rc: int | None = None
    summary: dict = field(default_factory=dict)
    error: str | None = None
    busy: float | None = None  # the whole machine's CPU busy fraction over the run

    def _run_events(self) -> tuple[dict | None, dict | None]:
        start = stop = None
        for e in self.summary.get("events", []):
            if e.get("kind") != "run":
                continue
            if e.get("text", "").startswith("start") and start is None:
                start = e
            elif e.get("text", "").startswith("stop"):
                stop = e
        return start, stop

    @property
    def n_cycles(self) -> int | None:
        start, _ = self._run_events()
        m = re.search(r"(\d+) cycles", start["text"]) if start else None
        return int(m.group(1)) if m else None

    @property
    def stop_reason(self) -> str | None:
        _, stop = self._run_events()
        return stop["text"].partition(":")[2].strip() if stop else None

    @property
    def run_window(self) -> tuple[float | None, float | None]:
        start, stop = self._run_events()
        return (start["wall"] if start else None), (stop["wall"] if stop else None)

    @property
    def phase_s(self) -> float | None:
        t0, t1 = self.run_window
        return t1 - t0 if t0 is not None and t1 is not None else None

    @property
    def startup_s(self) -> float | None:
        t0, _ = self.run_window
        return t0 - self.t_launch if t0 is not None else None  # both CLOCK_MONOTONIC, system-wide

    @property
    def wall_s(self) -> float:
        return self.t_exit - self.t_launch

    @property
    def period_s(self) -> float:
        return float(self.summary.get("period_s") or 0.002)

    @property
    def cycles_run(self) -> int | None:
        """Cycles released in the run phase: all of them once the run is done."""
        if self.stop_reason == "done":
            return self.n_cycles
        _, stop = self._run_events()
        return int(stop["cycle"]) + 1 if stop and stop.get("cycle", -1) >= 0 else None

    @property
    def failure(self) -> str | None:
        """Why this run does not count as complete, or None."""
        if self.error:
            return self.error
        ex = self.summary.get("exit", {})
        if self.rc != 0:
            stopped = f"; the run stopped: {self.stop_reason}" if self.stop_reason not in (None, "done") else ""
            return f"hil run exited {self.rc}: {ex.get('reason', 'no summary')}{stopped}"
        if self.stop_reason != "done":
            return f"the run stopped: {self.stop_reason or 'never started'}"
        if not self.summary.get("complete"):
            return "summary incomplete (a node's record is missing)"
        return None

    def node(self, name: str) -> dict:
        return next((n for n in self.summary.get("nodes", []) if n.get("name") == name), {})


def bench_config():
    """The default config on the bench's own ports."""
    from hil.config import load_config

    cfg = load_config()
    bus = {b: dict(getattr(cfg.bus, b).model_dump(mode="python"), port=p) for b, p in BENCH_PORTS.items()}
    # with_overrides merges one level deep: each bus is replaced as a whole dict.
    return cfg.with_overrides(bus=bus)


def write_bench_config(root: Path) -> Path:
    from hil.config import dump_config

    path = root / "bench-config.json"
    dump_config(bench_config(), path)
    return path


def hil_command() -> list[str]:
    return [sys.executable, "-m", "hil.cli"]


def _stop(proc: subprocess.Popen) -> None:
    """Ctrl-C to `hil run` (it takes its nodes down and writes the record), then SIGKILL its group."""
    with contextlib.suppress(ProcessLookupError):
        proc.send_signal(signal.SIGINT)
    try:
        proc.wait(STOP_GRACE_S)
    except subprocess.TimeoutExpired:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()


def run_hil(config: Path, out: Path, mode: str, beside: Cyclictest | None = None, rerun: str = "off") -> StackRun:
    """`hil run CONFIG --out OUT --mode MODE --rerun RERUN` in a subprocess, its output in OUT/hil-run.txt.
    Rerun is off unless asked for (`--rerun` of the bench: "save", the recording without a viewer)."""
    run = StackRun(mode, out)
    out.mkdir(parents=True, exist_ok=True)
    cmd = [*hil_command(), "run", str(config), "--out", str(out), "--mode", mode, "--rerun", rerun]
    c0 = cpu_times()
    with open(out / "hil-run.txt", "w") as log:
        if beside is not None:
            beside.start()
        run.t_launch = time.monotonic()
        try:
            # Its own session: a terminal's Ctrl-C reaches the bench, which stops the run in order.
            proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT,
                                    start_new_session=True)
        except OSError as exc:
            run.error = f"cannot start hil run: {exc}"
        else:
            try:
                run.rc = proc.wait(RUN_TIMEOUT_S)
            except subprocess.TimeoutExpired:
                run.error = f"hil run did not end in {RUN_TIMEOUT_S:g} s; stopped"
                _stop(proc)
                run.rc = proc.returncode
            except BaseException:
                _stop(proc)
                raise
        run.t_exit = time.monotonic()
    run.busy = busy_between(c0, cpu_times())
    try:
        run.summary = json.loads((out / "summary.json").read_text())
    except (OSError, ValueError) as exc:
        run.error = run.error or f"no summary.json ({exc}); see {out / 'hil-run.txt'}"
    return run


def stack_cpu(summary: dict) -> tuple[float | None, list[str]]:
    """CPU seconds of the whole stack in the run phase, and which records lacked their figure."""
    total, missing = 0.0, []
    for n in summary.get("nodes", []):
        v = n.get("cpu_run_s")
        if v is None:
            missing.append(f"nodes[{n.get('name')}].cpu_run_s")
        else:
            total += float(v)
    tap = (summary.get("bus_tap") or {}).get("cpu_run_s")
    if tap is None:
        missing.append("bus_tap.cpu_run_s")
    else:
        total += float(tap)
    launcher = (summary.get("launcher") or {}).get("cpu_s")
    if launcher is None:
        missing.append("launcher.cpu_s")
    else:
        total += float(launcher)
    if not summary.get("nodes"):
        missing.append("nodes")
    return (None if missing else total), missing


def exit_text(run: StackRun) -> str:
    ex = run.summary.get("exit", {})
    why = run.failure
    base = f"exit {run.rc}: {ex.get('reason', '-')}; wall {run.wall_s:.1f} s"
    if run.busy is not None:
        pollers = ((run.summary.get("idle_poll") or {}).get("pollers") or {}).get("cpus")
        base += f"; all CPUs {pc_text(run.busy)} busy during it (the stack included" + (
            ", and the idle pollers' spinning)" if pollers else ")")
    return base + (f"; NOT COMPLETE: {why}" if why else "") + f"; {run.out}"
