"""`hil bench loop`: the 9-process stack's speed on this machine, every figure beside its target.

One run of each, started as a user starts them (`hil run CONFIG --out DIR --mode M`, a subprocess), on
the default config (configs/default.toml: CT3 on T1) but on the bench's own bus ports (BENCH_PORTS, in
a config JSON written into the bench's folder), inside a private network namespace when root, so that
the bench can run beside another `hil run`:

* realtime, with cyclictest beside it (started just before, stopped when `hil run` exits; same period,
  same scheduling class and priority as the supervisor): the dynamics deadline misses, the torque
  latency, the supervisor's release lateness against cyclictest's wake-up latency over the same run
  phase, and the whole stack's CPU share of the machine;
* lockstep, with the bus tap logging: the run phase's real-time factor, the start-up (launch to the
  supervisor's START) and the whole run's wall time as a user sees it;
* with `--load`, realtime again beside a CPU hog of the bench's own (one busy loop per CPU at nice 0,
  killed after the run whatever happens): how the scheduling degrades. No target;
* with `--rerun`, realtime and lockstep again with the Rerun recording on (`hil run --rerun save`: the
  monitor process and DIR/run.rrd; the other runs are `--rerun off`), each judged against its run with
  Rerun off in this bench (RERUN_TARGETS, `rerun_` keys): misses within +0.5 points, the stack's CPU
  (the monitor's included) within +10 % of the machine, lockstep at most 1.3x slower.

Per node (and the bus tap) it shows where the time goes: wake lateness (frame arrival to handling),
execution time, lateness, CPU per cycle in the run phase, and the scheduling each process got.

Targets are printed beside the figures; nothing here asserts them. `--json PATH` writes every figure
under the keys of TARGETS (and the loaded_ ones), with the machine and the per-node table. The run
folders are kept and printed. The bench never installs anything: without cyclictest (Debian rt-tests)
it says so and the figures that need it have no verdict.
"""

from __future__ import annotations

import contextlib
import json
import os
import platform
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

from rich.console import Console
from rich.table import Table

BENCH_PORTS = {"ctrl": 47010, "wiring": 47011}
RUN_TIMEOUT_S = 30.0  # one `hil run`, launch to exit, before the bench stops it (a healthy one: 5-15 s)
STOP_GRACE_S = 15.0  # after SIGINT, for `hil run` to take its nodes down and write the record
CYCLICTEST_MAX_S = 150.0  # cyclictest's own -D bound, in case the bench dies before stopping it
BUSY_SAMPLE_S = 1.0
RELEASE_VS_CYCLICTEST = 3.0  # the supervisor's release lateness p99 <= this x cyclictest's p99
MIN_WINDOW_SAMPLES = 100  # fewer cyclictest samples in the run phase than this: use them all


@dataclass(frozen=True)
class Target:
    op: str | None  # "<=", ">=", or None: a reference figure, or no target
    value: float | None
    text: str
    unit: str


# The figures, keyed as in the JSON (other tools read these keys), in the order printed.
TARGETS: dict[str, Target] = {
    "realtime_miss_rate": Target("<=", 0.01, "<= 1% (aim 0.1%)", "fraction of cycles"),
    "realtime_latency_p50_us": Target("<=", 300.0, "<= 300 us", "us"),
    "realtime_latency_p99_us": Target("<=", 800.0, "<= 800 us", "us"),
    "release_lateness_p99_us": Target("<=", None, f"<= {RELEASE_VS_CYCLICTEST:g}x cyclictest_p99_us", "us"),
    "cyclictest_p99_us": Target(None, None, "(reference)", "us"),
    "stack_cpu_fraction": Target("<=", 0.30, "<= 30% of the machine (aim 15%)", "fraction of all CPUs"),
    "lockstep_rtf": Target(">=", 3.0, ">= 3x (aim 6x)", "x real time"),
    "startup_s": Target("<=", 1.5, "<= 1.5 s", "s"),
    "lockstep_wall_s": Target("<=", 3.0, "<= 3 s", "s"),
}
NO_TARGET = Target(None, None, "none", "")
# `--rerun`: the same runs again with the Rerun recording on (`hil run --rerun save`: the monitor process
# and DIR/run.rrd, no viewer), each judged against its run with Rerun off in the same bench.
RERUN_MISS_PP = 0.005  # realtime misses within +0.5 percentage points of off
RERUN_CPU_FRACTION = 0.10  # the stack's CPU within +10 % of the machine of off
RERUN_LOCKSTEP_SLOWDOWN = 1.3  # lockstep no more than 1.3x slower
RERUN_TARGETS: dict[str, Target] = {
    "rerun_realtime_miss_rate": Target("<=", None, "<= off + 0.5 pp", "fraction of cycles"),
    "rerun_stack_cpu_fraction": Target("<=", None, "<= off + 10% of the machine", "fraction of all CPUs"),
    "rerun_monitor_cpu_fraction": Target(None, None, "(reference)", "fraction of all CPUs"),
    "rerun_lockstep_rtf": Target(">=", None, f">= off / {RERUN_LOCKSTEP_SLOWDOWN:g}", "x real time"),
    "rerun_lockstep_slowdown": Target("<=", RERUN_LOCKSTEP_SLOWDOWN, f"<= {RERUN_LOCKSTEP_SLOWDOWN:g}x",
                                      "x (off RTF / on RTF)"),
    "rerun_lockstep_wall_s": Target(None, None, "(reference: with DIR/run.rrd written)", "s"),
}
LOADED_KEYS = ("loaded_realtime_miss_rate", "loaded_realtime_latency_p50_us", "loaded_realtime_latency_p99_us",
               "loaded_release_lateness_p99_us")


def judge(value: float | None, op: str | None, target: float | None) -> bool | None:
    """Whether `value` meets `op target`; None when there is nothing to judge."""
    if value is None or op is None or target is None:
        return None
    return bool(value <= target) if op == "<=" else bool(value >= target)


@dataclass
class Figure:
    key: str
    label: str
    value: float | None
    text: str  # the figure as printed, with its context
    target: Target
    target_value: float | None = None  # defaults to target.value
    target_text: str | None = None  # defaults to target.text
    met: bool | None = None
    why: str = ""  # printed beside the verdict

    def to_json(self) -> dict:
        return {"value": self.value, "target": self.target_text or self.target.text,
                "target_value": self.target_value, "met": self.met, "unit": self.target.unit,
                **({"note": self.why} if self.why else {})}


def figure(key: str, label: str, value: float | None, text: str, *, target: Target | None = None,
           target_value: float | None = None, target_text: str | None = None, failed: str | None = None,
           met: bool | None = None, why: str = "", judged: bool = True) -> Figure:
    """A figure judged against its target. `failed`: the run it comes from did not complete, so the
    target is not met whatever the value. `judged=False`: no verdict (met stays None)."""
    t = target or TARGETS[key]
    tv = t.value if target_value is None else target_value
    if judged and met is None:
        met = judge(value, t.op, tv)
    if failed and t.op is not None and judged:
        met, why = False, failed if not why else f"{why}; {failed}"
    return Figure(key, label, value, text, t, tv, target_text, met if judged else None, why)


# --- cyclictest ----------------------------------------------------------------------------------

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


def pct(values: list[float] | list[int]) -> dict[str, float | None]:
    import numpy as np

    from hil.node import percentiles  # the stack's own percentiles, so that the two compare

    return percentiles(np.asarray(values, dtype=float))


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


# --- the stack --------------------------------------------------------------------------------------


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
    c0 = _cpu_times()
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
    run.busy = _busy_between(c0, _cpu_times())
    try:
        run.summary = json.loads((out / "summary.json").read_text())
    except (OSError, ValueError) as exc:
        run.error = run.error or f"no summary.json ({exc}); see {out / 'hil-run.txt'}"
    return run


HOG_CODE = (
    "import ctypes, os, signal\n"
    "ctypes.CDLL(None).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG: gone with the bench\n"
    "try:\n    os.nice(-os.nice(0))\nexcept OSError:\n    pass\n"
    "while True:\n    pass\n"
)


@contextlib.contextmanager
def cpu_hog(n: int) -> Iterator[list[subprocess.Popen]]:
    """`n` busy loops at nice 0 (one per CPU), killed on the way out whatever happened."""
    procs: list[subprocess.Popen] = []
    try:
        for _ in range(n):
            procs.append(subprocess.Popen([sys.executable, "-c", HOG_CODE], stdin=subprocess.DEVNULL,
                                          stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
        yield procs
    finally:
        for p in procs:
            with contextlib.suppress(ProcessLookupError):
                p.kill()
        for p in procs:
            p.wait()


# --- machine --------------------------------------------------------------------------------------


def _cpu_times() -> tuple[int, int] | None:
    try:
        with open("/proc/stat") as fh:
            vals = [int(x) for x in fh.readline().split()[1:]]
    except (OSError, ValueError):
        return None
    idle = vals[3] + (vals[4] if len(vals) > 4 else 0)
    return sum(vals), idle


def _busy_between(a: tuple[int, int] | None, b: tuple[int, int] | None) -> float | None:
    if a is None or b is None or b[0] <= a[0]:
        return None
    return 1.0 - (b[1] - a[1]) / (b[0] - a[0])


def cpu_busy(seconds: float = BUSY_SAMPLE_S) -> float | None:
    """Fraction of all CPUs busy over the next `seconds` (other jobs on the machine)."""
    a = _cpu_times()
    time.sleep(seconds)
    return _busy_between(a, _cpu_times())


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
            f"CPU busy {_pc(busy)} of {m['nproc']} CPUs over {m['cpu_busy_sample_s']:g} s "
            f"(other jobs on the machine)")


# --- the figures ------------------------------------------------------------------------------------


def _pc(x: float | None, digits: int = 0) -> str:
    return "-" if x is None else f"{x * 100:.{digits}f}%"


def _us(v: float | None) -> str:
    if v is None:
        return "-"
    return f"{v:.0f}" if abs(v) >= 100 else f"{v:.1f}"


def realtime_figures(run: StackRun | None, cyc: CyclicResult | None, cyc_note: str, cyc_policy: dict | None,
                     ncpu: int, prefix: str = "") -> list[Figure]:
    """The realtime run's figures; with prefix "loaded_": the loaded run's, without targets."""
    loaded = bool(prefix)

    def tgt(key: str) -> Target:
        return Target(None, None, NO_TARGET.text, TARGETS[key].unit) if loaded else TARGETS[key]

    label_pre = "loaded: " if loaded else "realtime: "
    failed = run.failure if run is not None else "not run"
    s = run.summary if run is not None else {}
    d = s.get("deadline") or {}
    n = (run.cycles_run if run is not None else None) or d.get("cycles_run")
    rate = d.get("miss_rate")
    figs = [figure(f"{prefix}realtime_miss_rate", f"{label_pre}dynamics deadline misses", rate,
                   f"{_pc(rate, 2)} ({d.get('misses', '-')} of {n if n is not None else '-'} cycles, deadline "
                   f"{_us(d.get('deadline_us'))} us)" if rate is not None else "no figure (see the run's exit below)",
                   target=tgt("realtime_miss_rate"), failed=failed)]
    lat = d.get("torque_latency_us") or {}
    for q in ("p50", "p99"):
        v = lat.get(q)
        figs.append(figure(f"{prefix}realtime_latency_{q}_us", f"{label_pre}torque latency {q}", v,
                           f"{_us(v)} us" if v is not None else "-", target=tgt(f"realtime_latency_{q}_us"),
                           failed=failed))
    sup = run.node("supervisor") if run is not None else {}
    p99 = (sup.get("lateness_us") or {}).get("p99")
    rel_text = f"{_us(p99)} us" if p99 is not None else "no figure (no supervisor record)"
    if sup.get("cycles") is not None:
        rel_text += f" ({sup['cycles']} releases, {_sched_text(sup.get('sched'))})"
    if loaded:
        figs.append(figure(f"{prefix}release_lateness_p99_us", f"{label_pre}supervisor release lateness p99",
                           p99, rel_text, target=tgt("release_lateness_p99_us"), failed=failed))
        return figs

    # cyclictest over the same run phase, at the supervisor's scheduling.
    t0, t1 = run.run_window if run is not None else (None, None)
    cyc_p99 = None
    if cyc is not None:
        win = cyc.window(t0, t1)
        where = "in the run phase"
        if len(win) < MIN_WINDOW_SAMPLES:
            win, where = cyc.window(None, None), "launch to exit (too few in the run phase)"
        c = pct(win)
        cyc_p99 = c["p99"]
        prio = _sched_text(cyc_policy) if cyc_policy and cyc_policy.get("priority") else "SCHED_OTHER"
        cyc_text = (f"{_us(cyc_p99)} us (p50 {_us(c['p50'])}, max {_us(c['max'])}; {len(win)} wake-ups {where}, "
                    f"{prio})")
    else:
        cyc_text = cyc_note
    sup_sched = sup.get("sched") or {}
    same = cyc_policy is not None and _same_sched(sup_sched, cyc_policy)
    figs_cyc = figure("cyclictest_p99_us", "cyclictest wake-up latency p99, beside the realtime run", cyc_p99,
                      cyc_text, judged=False)
    if cyc is not None and sup_sched and not same:
        figs_cyc.why = f"ran at {cyc_policy}, the supervisor got {sup_sched}: not comparable"
    why = ""
    tv = None
    if cyc_p99 is None:
        why = "no cyclictest figure"
    elif not same:
        why = "cyclictest's scheduling differs from the supervisor's"
    else:
        tv = RELEASE_VS_CYCLICTEST * max(cyc_p99, 1.0)
        if p99 is not None:
            why = f"{p99 / max(cyc_p99, 1.0):.1f}x"
    rel = figure("release_lateness_p99_us", "realtime: supervisor release lateness p99", p99,
                 rel_text, target_value=tv, failed=failed if tv is not None else None, why=why,
                 target_text=(f"<= {RELEASE_VS_CYCLICTEST:g}x cyclictest p99 ({tv:.0f} us)" if tv is not None
                              else None), judged=tv is not None)
    figs += [rel, figs_cyc]
    figs.append(stack_cpu_figure(run, ncpu))
    return figs


def _same_sched(node_sched: dict, cyc_policy: dict) -> bool:
    if node_sched.get("policy") != cyc_policy.get("policy"):
        return False
    if node_sched.get("cpu") != cyc_policy.get("cpu"):
        return False
    return node_sched.get("policy") != "SCHED_FIFO" or node_sched.get("priority") == cyc_policy.get("priority")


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


def stack_cpu_figure(run: StackRun | None, ncpu: int) -> Figure:
    label = "realtime: the whole stack's CPU, run phase"
    if run is None:
        return figure("stack_cpu_fraction", label, None, "not run", failed="not run")
    cpu_s, missing = stack_cpu(run.summary)
    phase = run.phase_s
    if cpu_s is None or phase is None or phase <= 0:
        why = f"missing {', '.join(missing)}" if missing else "no run phase"
        return figure("stack_cpu_fraction", label, None, f"no figure ({why})", failed=run.failure)
    frac = cpu_s / (phase * ncpu)
    text = f"{_pc(frac, 1)} of {ncpu} CPUs ({cpu_s:.2f} CPU-s in {phase:.2f} s)"
    pollers = (run.summary.get("idle_poll") or {}).get("pollers") or {}
    if pollers.get("cpus"):
        # Like the kernel's idle polling (PM QoS), not the stack's work: said beside it, not in it.
        text += f"; idle pollers on CPUs {pollers['cpus']} spun {pollers.get('cpu_s') or 0.0:.2f} CPU-s apart from it"
    return figure("stack_cpu_fraction", label, frac, text, failed=run.failure)


def lockstep_figures(run: StackRun | None, rt: StackRun | None) -> list[Figure]:
    failed = run.failure if run is not None else "not run"
    if run is None:
        return [figure(k, k, None, "not run", failed=failed) for k in ("lockstep_rtf", "startup_s", "lockstep_wall_s")]
    phase, n, T = run.phase_s, run.cycles_run, run.period_s
    if phase and n:
        rtf = n * T / phase
        rtf_text = f"{rtf:.2f}x ({n * T:.3f} s simulated in {phase:.2f} s, {n} cycles)"
    elif run.run_window[0] is not None:
        done = run.node("supervisor").get("cycles")
        rtf, rtf_text = None, f"no stop event: {done if done is not None else '?'} of {run.n_cycles} cycles done"
    else:
        rtf, rtf_text = None, "no run phase: the run never started"
    su = run.startup_s
    su_text = f"{su:.2f} s" if su is not None else "no START"
    if rt is not None and rt.startup_s is not None:
        su_text += f" (realtime run: {rt.startup_s:.2f} s)"
    if su is not None and run.summary.get("startup_s") is not None:
        su_text += f"; {run.summary['startup_s']:.2f} s of it in run_stack"
    whole = run.wall_s
    parts = []
    if su is not None:
        parts.append(f"start-up {su:.1f}")
    if phase is not None:
        parts.append(f"run {phase:.1f}")
    if su is not None and phase is not None:
        parts.append(f"stop + collect {whole - su - phase:.1f}")
    whole_text = f"{whole:.2f} s" + (f" ({', '.join(parts)} s)" if parts else "")
    return [
        figure("lockstep_rtf", "lockstep: real-time factor, run phase, bus tap logging", rtf, rtf_text,
               failed=failed),
        # Start-up is judged on its own: what the run did after START does not change it.
        figure("startup_s", "start-up: launch of hil run to START (lockstep)", su, su_text,
               failed=None if su is not None else failed),
        figure("lockstep_wall_s", "lockstep: the whole T1 run, launch of hil run to exit", whole, whole_text,
               failed=failed),
    ]


# --- per node -----------------------------------------------------------------------------------------

LATENESS_IS = {
    "supervisor": "release lateness: timer due to SYNC sent",
    "dynamics": "SYNC arrival to its compute (the last joint state in)",
    "plant": "as recorded (the plant records 0)",
}
JOINT_LATENESS_IS = ("wake lateness (SYNC arrival to handling); the joint controller's recorded lateness, "
                     "SYNC arrival to its compute, is always 0")
TAP_ROW = "bus_tap"


def _p2(d: dict | None) -> dict | None:
    return None if not d else {"p50": d.get("p50"), "p99": d.get("p99")}


def node_figures(run: StackRun | None) -> dict[str, dict]:
    """Per node (and the bus tap): where the time goes in the run phase."""
    if run is None:
        return {}
    cycles = run.cycles_run
    out: dict[str, dict] = {}

    def per_cycle(cpu: float | None) -> float | None:
        return None if cpu is None or not cycles else float(cpu) / cycles * 1e6

    for n in run.summary.get("nodes", []):
        name = n.get("name", "?")
        joint = name.startswith("joint_")
        out[name] = {
            "sched": n.get("sched"),
            "wake_lateness_us": _p2(n.get("wake_lateness_us")),
            "exec_us": _p2(n.get("exec_us")),
            "lateness_us": _p2(n.get("wake_lateness_us") if joint else n.get("lateness_us")),
            "lateness_is": JOINT_LATENESS_IS if joint else LATENESS_IS.get(name, "as recorded"),
            **({"recorded_lateness_us": _p2(n.get("lateness_us"))} if joint else {}),
            "cpu_run_s": n.get("cpu_run_s"),
            "cpu_per_cycle_us": per_cycle(n.get("cpu_run_s")),
            "wakeups_per_cycle": None if n.get("wakeups_run") is None or not cycles else n["wakeups_run"] / cycles,
            "cycles": n.get("cycles"),
            "misses": n.get("misses"),
            **({"missing": True} if n.get("missing") else {}),
        }
    tap = run.summary.get("bus_tap") or {}
    out[TAP_ROW] = {
        "sched": tap.get("sched"),
        "wake_lateness_us": _p2(tap.get("wake_lateness_us")),
        "exec_us": _p2(tap.get("exec_us")),
        "lateness_us": _p2(tap.get("lateness_us")),
        "lateness_is": "the tap polls every 10 ms; no lateness recorded",
        "cpu_run_s": tap.get("cpu_run_s"),
        "cpu_per_cycle_us": per_cycle(tap.get("cpu_run_s")),
        "wakeups_per_cycle": None if tap.get("polls_run") is None or not cycles else tap["polls_run"] / cycles,
        "cycles": cycles,
        "not_recorded": [k for k in ("sched", "wake_lateness_us", "exec_us", "lateness_us") if tap.get(k) is None],
    }
    return out


def _sched_text(s: dict | None) -> str:
    if not s:
        return "-"
    cpu = f" cpu{s['cpu']}" if s.get("cpu") is not None else ""
    if s.get("policy") == "SCHED_FIFO":
        return f"FIFO {s.get('priority')}{cpu}"
    txt = f"OTHER nice {s.get('nice', 0)}{cpu}"
    return txt + (" (FIFO refused)" if s.get("fifo_refused") else "")


def _pair(d: dict | None) -> str:
    return "-" if not d else f"{_us(d.get('p50'))} / {_us(d.get('p99'))}"


def node_table(nodes: dict[str, dict], title: str) -> Table:
    t = Table(title=title, title_justify="left", caption_justify="left",
              caption="wake: frame arrival to handling; exec: compute per cycle; lateness: supervisor = release "
                      "(timer due to SYNC sent), dynamics = SYNC to its compute, joint_k = their wake "
                      "lateness, since their recorded lateness (SYNC arrival to compute) is always 0; "
                      "the supervisor's exec and the plant's lateness are recorded as 0 (not measured); "
                      "CPU: run-phase CPU time / cycles; wakes: returns from a blocking wait (a frame or a "
                      "timer; the tap's polls) per cycle. -: not in the record.")
    t.add_column("node", overflow="fold")
    t.add_column("scheduling", overflow="fold")
    for h in ("wake p50 / p99", "exec p50 / p99", "lateness p50 / p99"):
        t.add_column(h, justify="right", overflow="fold")
    t.add_column("CPU / cycle", justify="right", overflow="fold")
    t.add_column("wakes", justify="right", overflow="fold")
    for name, e in nodes.items():
        label = name
        cpu, wakes = e.get("cpu_per_cycle_us"), e.get("wakeups_per_cycle")
        t.add_row(label, _sched_text(e.get("sched")), _pair(e.get("wake_lateness_us")),
                  _pair(e.get("exec_us")), _pair(e.get("lateness_us")), "-" if cpu is None else f"{_us(cpu)} us",
                  "-" if wakes is None else f"{wakes:.2f}")
    return t


def worst_joint_wake(nodes: dict[str, dict]) -> dict[str, float | None]:
    worst: dict[str, float | None] = {"p50": None, "p99": None}
    for name, e in nodes.items():
        if not name.startswith("joint_"):
            continue
        for q, v in (e.get("wake_lateness_us") or {}).items():
            if v is not None and (worst[q] is None or v > worst[q]):
                worst[q] = v
    return worst


# --- output -------------------------------------------------------------------------------------------


def _verdict(f: Figure) -> str:
    if f.target.op is None:
        return "-" if not f.why else f.why
    v = "n/a" if f.met is None else ("yes" if f.met else "NO")
    return v + (f" ({f.why})" if f.why else "")


FIGURES_CAPTION = (
    "torque latency: SYNC to TORQUE_CMD complete; joint wake lateness: SYNC arrival to handling (what a "
    "joint controller records as its lateness, arrival to compute, is always 0); release lateness: the "
    "supervisor's timer due to SYNC sent; cyclictest: same period and scheduling as the supervisor, its "
    "wake-ups within the realtime run phase; stack CPU: every node's, the bus tap's and the launcher's CPU "
    "time in the run phase / (run-phase wall x nproc); real-time factor: cycles x period / run-phase wall.")


def figures_table(figs: list[Figure], title: str, extra: list[tuple[str, str]] = ()) -> Table:
    t = Table(title=title, title_justify="left", caption=FIGURES_CAPTION, caption_justify="left", expand=True)
    t.add_column("measurement", overflow="fold", ratio=9)
    t.add_column("figure", overflow="fold", ratio=11)
    t.add_column("target", overflow="fold", ratio=6)
    t.add_column("met", overflow="fold", ratio=4)
    for f in figs:
        t.add_row(f.label, f.text, f.target_text or f.target.text, _verdict(f))
    for label, text in extra:
        t.add_row(label, text, "", "")
    return t


def result_json(figs: list[Figure], machine: dict, nodes: dict, extra: dict) -> dict:
    out: dict = {"machine": machine}
    for f in figs:
        out[f.key] = f.to_json()
    out["nodes"] = nodes
    out.update(extra)
    return out


def _exit_text(run: StackRun) -> str:
    ex = run.summary.get("exit", {})
    why = run.failure
    base = f"exit {run.rc}: {ex.get('reason', '-')}; wall {run.wall_s:.1f} s"
    if run.busy is not None:
        pollers = ((run.summary.get("idle_poll") or {}).get("pollers") or {}).get("cpus")
        base += f"; all CPUs {_pc(run.busy)} busy during it (the stack included" + (
            ", and the idle pollers' spinning)" if pollers else ")")
    return base + (f"; NOT COMPLETE: {why}" if why else "") + f"; {run.out}"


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


def monitor_cpu(summary: dict) -> float | None:
    """The Rerun monitor's CPU seconds in the run phase (all its threads), or None."""
    v = ((summary.get("rerun") or {}).get("monitor") or {}).get("cpu_run_s")
    return None if v is None else float(v)


def rerun_figures(rt: StackRun | None, ls: StackRun | None, rt_on: StackRun | None, ls_on: StackRun | None,
                  ncpu: int) -> list[Figure]:
    """Rerun on against off, each pair from this bench: misses, the stack's CPU (the monitor in it), lockstep."""
    T = RERUN_TARGETS
    figs = []
    off_rate = ((rt.summary.get("deadline") or {}).get("miss_rate")) if rt is not None else None
    on_rate = ((rt_on.summary.get("deadline") or {}).get("miss_rate")) if rt_on is not None else None
    failed = rt_on.failure if rt_on is not None else "not run"
    tv = None if off_rate is None else off_rate + RERUN_MISS_PP
    text = f"{_pc(on_rate, 2)} on, {_pc(off_rate, 2)} off" if on_rate is not None else "no figure"
    if on_rate is not None and off_rate is not None:
        text += f" ({(on_rate - off_rate) * 100:+.2f} pp)"
    figs.append(figure("rerun_realtime_miss_rate", "Rerun on: realtime deadline misses", on_rate, text,
                       target=T["rerun_realtime_miss_rate"], target_value=tv, failed=failed, judged=tv is not None,
                       target_text=None if tv is None else f"<= off + 0.5 pp ({_pc(tv, 2)})"))

    def cpu_frac(run: StackRun | None, with_monitor: bool) -> tuple[float | None, float | None]:
        if run is None or not run.phase_s:
            return None, None
        cpu, _ = stack_cpu(run.summary)
        mon = monitor_cpu(run.summary) if with_monitor else 0.0
        if cpu is None or mon is None:
            return None, None
        return (cpu + mon) / (run.phase_s * ncpu), mon / (run.phase_s * ncpu)

    off_cpu, _ = cpu_frac(rt, False)
    on_cpu, mon = cpu_frac(rt_on, True)
    tv = None if off_cpu is None else off_cpu + RERUN_CPU_FRACTION
    text = f"{_pc(on_cpu, 1)} on, {_pc(off_cpu, 1)} off" if on_cpu is not None else "no figure (no monitor record)"
    if on_cpu is not None and off_cpu is not None:
        text += f" ({(on_cpu - off_cpu) * 100:+.1f} points; the monitor {_pc(mon, 1)})"
    figs.append(figure("rerun_stack_cpu_fraction", "Rerun on: the whole stack's CPU, monitor included", on_cpu,
                       text, target=T["rerun_stack_cpu_fraction"], target_value=tv, failed=failed,
                       judged=tv is not None, target_text=None if tv is None else f"<= off + 10% ({_pc(tv, 1)})"))
    figs.append(figure("rerun_monitor_cpu_fraction", "Rerun on: the monitor's own CPU, run phase", mon,
                       _pc(mon, 1) if mon is not None else "no figure", target=T["rerun_monitor_cpu_fraction"],
                       judged=False))

    def rtf(run: StackRun | None) -> float | None:
        if run is None or not run.phase_s or not run.cycles_run:
            return None
        return run.cycles_run * run.period_s / run.phase_s

    off_rtf, on_rtf = rtf(ls), rtf(ls_on)
    failed = ls_on.failure if ls_on is not None else "not run"
    tv = None if off_rtf is None else off_rtf / RERUN_LOCKSTEP_SLOWDOWN
    figs.append(figure("rerun_lockstep_rtf", "Rerun on: lockstep real-time factor, run phase", on_rtf,
                       f"{on_rtf:.2f}x on, {off_rtf:.2f}x off" if on_rtf and off_rtf else "no figure",
                       target=T["rerun_lockstep_rtf"], target_value=tv, failed=failed, judged=tv is not None,
                       target_text=None if tv is None else f">= off / 1.3 ({tv:.2f}x)"))
    slow = off_rtf / on_rtf if on_rtf and off_rtf else None
    figs.append(figure("rerun_lockstep_slowdown", "Rerun on: lockstep slowdown against off", slow,
                       f"{slow:.2f}x" if slow is not None else "no figure", target=T["rerun_lockstep_slowdown"],
                       failed=failed))
    wall = ls_on.wall_s if ls_on is not None and ls_on.rc is not None else None
    rec = ((ls_on.summary.get("rerun") or {}) if ls_on is not None else {})
    wtext = f"{wall:.2f} s (off {ls.wall_s:.2f} s)" if wall is not None and ls is not None else "no figure"
    if rec.get("error"):
        wtext += f"; recording not written: {rec['error']}"
    figs.append(figure("rerun_lockstep_wall_s", "Rerun on: the whole lockstep run, run.rrd written", wall, wtext,
                       target=T["rerun_lockstep_wall_s"], judged=False))
    return figs


def evaluate(rt: StackRun | None, ls: StackRun | None, lo: StackRun | None, cyc: CyclicResult | None,
             cyc_note: str, policy: dict | None, ncpu: int) -> list[Figure]:
    """Every figure of the runs, judged; the loaded ones only if there was a loaded run."""
    figs = realtime_figures(rt, cyc, cyc_note, policy, ncpu)
    figs += lockstep_figures(ls, rt)
    if lo is not None:
        figs += realtime_figures(lo, None, "", None, ncpu, prefix="loaded_")
    return figs


def print_results(con: Console, title: str, figs: list[Figure], nodes: dict[str, dict],
                  runs: dict[str, StackRun | None]) -> None:
    wake = worst_joint_wake(nodes)
    extra_rows = [("realtime: joint controllers' wake lateness, worst of 6 (not their recorded lateness: 0)",
                   f"p50 {_us(wake['p50'])} / p99 {_us(wake['p99'])} us")]
    con.print(figures_table(figs, title, extra_rows))
    for name, r in runs.items():
        if r is not None:
            con.print(f"{name} run: {_exit_text(r)}")
    con.print(node_table(nodes, "where the time goes: each process in the realtime run phase (us)"))


def main(json_path: str | Path | None = None, load: bool = False, console: Console | None = None,
         rerun: bool = False) -> int:
    con = console or (Console() if sys.stdout.isatty() else Console(width=100))
    t_begin = time.monotonic()
    from hil.bus.netns import enter_private_netns

    isolated = enter_private_netns()  # before any thread starts; every child inherits it
    root = Path(tempfile.mkdtemp(prefix="hil-bench-loop-"))
    cfg = bench_config()
    config = write_bench_config(root)
    machine = machine_info()
    ncpu = machine["nproc"]
    exe, cyc_where = find_cyclictest()
    policy = cyclictest_policy(cfg)
    machine["cyclictest"] = exe
    net = "private network namespace" if isolated else "ordinary namespace, 127.0.0.1 TTL 0"
    con.print(machine_text(machine))
    con.print(f"runs in {root} ({net}; ports ctrl {BENCH_PORTS['ctrl']}, wiring {BENCH_PORTS['wiring']}; "
              f"config {config}); {cfg.run.scheme} on {cfg.run.trajectory}, period {cfg.run.period_s * 1e3:g} ms")

    con.print("realtime run, cyclictest beside it ...")
    cyc_run = Cyclictest(exe, cfg.run.period_s, policy.get("priority"), root / "cyclictest.txt",
                         policy.get("cpu")) if exe else None
    try:
        rt = run_hil(config, root / "realtime", "realtime", beside=cyc_run)
    finally:
        cyc, cyc_note = cyc_run.stop() if cyc_run else (None, cyc_where)
    con.print("lockstep run ...")
    ls = run_hil(config, root / "lockstep", "lockstep")
    lo = None
    hog_pids: list[int] = []
    if load:
        con.print(f"realtime run beside a CPU hog ({ncpu} busy loops at nice 0) ...")
        with cpu_hog(ncpu) as hogs:
            hog_pids = [p.pid for p in hogs]
            lo = run_hil(config, root / "loaded", "realtime")
            hog_alive = all(p.poll() is None for p in hogs)
        if not hog_alive:
            lo.error = lo.error or "a CPU hog died during the run"

    rt_on = ls_on = None
    if rerun:
        con.print("realtime run, Rerun on (hil run --rerun save) ...")
        rt_on = run_hil(config, root / "realtime-rerun", "realtime", rerun="save")
        con.print("lockstep run, Rerun on ...")
        ls_on = run_hil(config, root / "lockstep-rerun", "lockstep", rerun="save")

    figs = evaluate(rt, ls, lo, cyc, cyc_note, policy, ncpu)
    if rerun:
        figs += rerun_figures(rt, ls, rt_on, ls_on, ncpu)
    nodes = node_figures(rt)
    print_results(con, f"hil bench loop: {cfg.run.scheme} on {cfg.run.trajectory}, {cfg.run.period_s * 1e3:g} ms, "
                       "9 processes + bus tap", figs, nodes, {"realtime": rt, "lockstep": ls, "loaded": lo,
                                                             "realtime-rerun": rt_on, "lockstep-rerun": ls_on})
    if lo is not None:
        con.print(f"loaded run: CPU hog pids {hog_pids} ({ncpu} busy loops at nice 0, killed after the run)")
    machine["loadavg_after"] = loadavg()
    machine["cpu_busy_during"] = {r.mode if r is not lo else "loaded": r.busy for r in (rt, ls, lo) if r is not None}
    extra = {"runs": {r.mode if r is not lo else "loaded": str(r.out) for r in (rt, ls, lo) if r is not None},
             "config": str(config), "isolated": isolated, "scheme": cfg.run.scheme,
             "trajectory": cfg.run.trajectory, "period_s": cfg.run.period_s,
             "cyclictest_policy": policy if exe else None}
    if rerun:
        extra["runs"].update({k: str(r.out) for k, r in (("realtime-rerun", rt_on), ("lockstep-rerun", ls_on))
                              if r is not None})
        extra["rerun_nodes"] = node_figures(rt_on)
    if lo is not None:
        extra["loaded_nodes"] = node_figures(lo)
        extra["loaded_hog"] = {"processes": ncpu, "nice": 0}
    con.print(f"load average after: {_la(machine['loadavg_after'])}; bench wall {time.monotonic() - t_begin:.1f} s; "
              f"runs kept in {root}")
    if json_path is not None:
        path = Path(json_path)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + ".tmp")
        tmp.write_text(json.dumps(result_json(figs, machine, nodes, extra), indent=2, default=float) + "\n")
        tmp.replace(path)
        con.print(f"wrote {path}")
    return 0


def _la(la: list[float] | None) -> str:
    return " ".join(f"{x:.2f}" for x in la) if la else "unknown"
