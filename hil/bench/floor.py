"""The stack against its floor, in the same bench: `hil.bench.probe` (the stack's 9-process cycle with raw
sockets only, what this machine allows) run interleaved with the stack, so that the stack is judged against
what the machine of the day gives, not only against absolute targets that the machine decides as much as
the code does.

`hil bench loop` runs `--pairs N` pairs (default 3). A pair is four runs, one after the other: the probe in
realtime, the stack in realtime, the probe in lockstep, the stack in lockstep; each stack run right after
the probe run it is compared with, both with their bus tap (the probe's `--tap`: it polls every 10 ms and
writes candump lines, as the stack's does), the probe over as many cycles as the stack's run. Per pair:

* `cpu_vs_probe`: the stack's CPU share of the machine in the realtime run phase (`stack_cpu_fraction`:
  every node's, the bus tap's and the launcher's) / the probe's (its `with_tap_cpu_fraction`); <= 1.5;
* `latency_p50_vs_probe`: the stack's torque latency p50 (`realtime_latency_p50_us`) / the probe's; <= 1.5;
* `lockstep_vs_probe`: the stack's lockstep real-time factor (`lockstep_rtf`) / the probe's; >= 0.6.

The ratios printed and written are the medians over the pairs of the per-pair ratios (`statistics.median`:
the mean of the middle two for an even number of pairs), with their range; `probe_cpu_fraction`,
`probe_latency_p50_us` and `probe_lockstep_rtf` are the medians over the pairs of the probe's own figures
(no target: the floor). `probe_pairs` in the JSON holds every pair: both sides, the three ratios, the
probe's whole figures and the folders and files of its four runs. A pair whose stack run or probe run did
not complete fails the ratios it enters (the probe's: it exited non-zero, wrote no figures, or its joint
controllers did not see every cycle's TORQUE_CMD: in lockstep all of them, in realtime 99 %).
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import statistics
import subprocess
import time
from dataclasses import dataclass, field
from pathlib import Path

from rich.table import Table

from hil.bench import probe
from hil.bench.cyclictest import CyclicResult
from hil.bench.figures import Figure, Target, figure, value_text
from hil.bench.runs import StackRun

PROBE_TIMEOUT_S = 60.0  # one probe run (a healthy one: its cycles' time + about a second)
# In realtime a TORQUE_CMD that comes after the next SYNC costs the probe's joint controllers that SYNC (they
# read on to the torque) and so, at the end, that cycle: a few such are the machine's hiccups, not a broken
# probe. In lockstep every cycle must go round (a lost frame stalls the chain and the run ends early).
PROBE_REALTIME_SEEN = 0.99
DEFAULT_PAIRS = 3

# The figures, keyed as in the JSON, in the order printed: each ratio, then the probe's own figure in it.
FLOOR_TARGETS: dict[str, Target] = {
    "cpu_vs_probe": Target("<=", 1.5, "<= 1.5x the probe's", "x (stack / probe)"),
    "probe_cpu_fraction": Target(None, None, "(reference: the floor)", "fraction of all CPUs"),
    "latency_p50_vs_probe": Target("<=", 1.5, "<= 1.5x the probe's", "x (stack / probe)"),
    "probe_latency_p50_us": Target(None, None, "(reference: the floor)", "us"),
    "lockstep_vs_probe": Target(">=", 0.6, ">= 0.6x the probe's", "x (stack / probe)"),
    "probe_lockstep_rtf": Target(None, None, "(reference: the floor)", "x real time"),
}
# ratio key: (the stack's figure, the probe's figure, the probe's key in its own JSON, the probe run's mode)
RATIOS: dict[str, tuple[str, str, str, str]] = {
    "cpu_vs_probe": ("stack_cpu_fraction", "probe_cpu_fraction", "with_tap_cpu_fraction", "realtime"),
    "latency_p50_vs_probe": ("realtime_latency_p50_us", "probe_latency_p50_us", "torque_latency_p50_us",
                             "realtime"),
    "lockstep_vs_probe": ("lockstep_rtf", "probe_lockstep_rtf", "rtf", "lockstep"),
}
LABELS = {
    "cpu_vs_probe": "against the probe: the stack's CPU / the probe's (realtime, both with their bus tap)",
    "probe_cpu_fraction": "the probe: CPU of its 9 processes and its tap, realtime",
    "latency_p50_vs_probe": "against the probe: torque latency p50, stack / probe",
    "probe_latency_p50_us": "the probe: torque latency p50, realtime",
    "lockstep_vs_probe": "against the probe: lockstep real-time factor, stack / probe",
    "probe_lockstep_rtf": "the probe: lockstep real-time factor, its tap logging",
}


@dataclass
class ProbeRun:
    """One probe process (`hil.bench.probe.command`) and the figures it wrote."""

    mode: str  # "realtime" or "lockstep"
    out: Path  # its JSON; its output beside it, .txt
    cycles: int
    rc: int | None = None
    fig: dict = field(default_factory=dict)
    error: str | None = None
    wall_s: float | None = None

    @property
    def failure(self) -> str | None:
        """Why this probe run does not count, or None."""
        if self.error:
            return self.error
        if self.rc != 0:
            return f"the probe exited {self.rc}; see {self.out.with_suffix('.txt')}"
        seen = self.fig.get("torques_seen")
        need = self.cycles if self.mode == "lockstep" else PROBE_REALTIME_SEEN * self.cycles
        if seen is None or seen < need:
            return f"the probe's cycle did not go round: {seen} of {self.cycles} TORQUE_CMD seen"
        return None

    def value(self, key: str) -> float | None:
        v = self.fig.get(key)
        return None if v is None else float(v)


def run_probe(out: Path, mode: str, cycles: int) -> ProbeRun:
    """The probe with its tap, in `mode`, as a process group of its own; its figures in `out`."""
    run = ProbeRun(mode, out, cycles)
    cmd = probe.command(mode == "lockstep", cycles, out)
    out.unlink(missing_ok=True)
    with open(out.with_suffix(".txt"), "w") as log:
        log.write(" ".join(cmd) + "\n")
        log.flush()
        t0 = time.monotonic()
        try:
            proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT,
                                    start_new_session=True)
        except OSError as exc:
            run.error = f"cannot start the probe: {exc}"
            return run
        try:
            run.rc = proc.wait(PROBE_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            run.error = f"the probe did not end in {PROBE_TIMEOUT_S:g} s; killed"
        finally:
            if proc.returncode is None:  # not reaped: its group (its nodes, its idle pollers) is still its own
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(proc.pid, signal.SIGKILL)
                proc.wait()
                run.rc = proc.returncode
        run.wall_s = time.monotonic() - t0
    try:
        run.fig = json.loads(out.read_text())
    except (OSError, ValueError) as exc:
        run.error = run.error or f"no probe figures ({exc}); see {out.with_suffix('.txt')}"
    return run


@dataclass
class Pair:
    """One pair of the bench: the probe then the stack in realtime, the probe then the stack in lockstep."""

    index: int  # from 1
    probe_rt: ProbeRun | None = None
    rt: StackRun | None = None
    cyc: CyclicResult | None = None
    cyc_note: str = ""
    probe_ls: ProbeRun | None = None
    ls: StackRun | None = None

    @property
    def suffix(self) -> str:
        """Of its run folders and files: none for the first pair (the bench's folders as they were)."""
        return "" if self.index == 1 else f"-{self.index}"


def ratio(stack: float | None, floor: float | None) -> float | None:
    return None if stack is None or not floor else stack / floor


def pair_record(pair: Pair, stack: dict[str, Figure]) -> dict:
    """A pair's figures: the stack's (from its runs' figures), the probe's, the ratios, what failed."""
    rec: dict = {"pair": pair.index}
    failures: dict[str, str] = {}
    for key, (stack_key, probe_key, probe_json, mode) in RATIOS.items():
        p = pair.probe_rt if mode == "realtime" else pair.probe_ls
        s = stack.get(stack_key)
        sv = s.value if s is not None else None
        pv = p.value(probe_json) if p is not None else None
        pf = p.failure if p is not None else "not run"
        sf = s.failure if s is not None else "not run"
        rec[stack_key], rec[probe_key], rec[key] = sv, pv, ratio(sv, pv)
        if pf:
            failures[probe_key] = f"probe {mode}: {pf}"
        if pf or sf:
            failures[key] = "; ".join([*([f"probe {mode}: {pf}"] if pf else []), *([f"stack {mode}: {sf}"]
                                                                                    if sf else [])])
    rec["failures"] = failures
    rec["probe_realtime"] = pair.probe_rt.fig if pair.probe_rt is not None else None
    rec["probe_lockstep"] = pair.probe_ls.fig if pair.probe_ls is not None else None
    rec["runs"] = {name: str(r.out) for name, r in (("probe_realtime", pair.probe_rt), ("realtime", pair.rt),
                                                     ("probe_lockstep", pair.probe_ls), ("lockstep", pair.ls))
                   if r is not None}
    return rec


def _spread(values: list[float]) -> str:
    return f"{min(values):.2f}x to {max(values):.2f}x"


def floor_figures(pairs: list[dict]) -> list[Figure]:
    """The ratios and the probe's figures over the pairs (`pair_record`s): each the median of the pairs'."""
    n = len(pairs)
    figs = []
    for key, t in FLOOR_TARGETS.items():
        values = [p.get(key) for p in pairs]
        have = [float(v) for v in values if v is not None]
        med = statistics.median(have) if have else None
        failed = "; ".join(f"pair {p['pair']}: {p['failures'][key]}" for p in pairs if key in p["failures"]) or None
        of = "" if len(have) == n else f" ({len(have)} of {n} with a figure)"
        if med is None:
            text = f"no figure ({failed or 'not run'})"
        elif key in RATIOS:
            stack_key, probe_key, _, _ = RATIOS[key]
            unit = FLOOR_TARGETS[probe_key].unit
            if n == 1:
                text = (f"{med:.2f}x (stack {value_text(pairs[0][stack_key], unit)}, "
                        f"probe {value_text(pairs[0][probe_key], unit)})")
            else:
                text = f"{med:.2f}x: the median of {n} pairs' ratios{of}, {_spread(have)} (each pair below)"
        else:
            text = value_text(med, t.unit)
            if n > 1:
                text += (f": the median of {n} pairs{of}, {value_text(min(have), t.unit)} to "
                         f"{value_text(max(have), t.unit)}")
        f = figure(key, LABELS[key], med, text, target=t, failed=failed, judged=t.op is not None)
        if t.op is None and failed:
            f.why = failed  # a reference figure has no verdict; what failed is still said
        f.extra = {"pairs": values, "min": min(have) if have else None, "max": max(have) if have else None}
        figs.append(f)
    return figs


def pairs_table(pairs: list[dict]) -> Table:
    """Pair by pair: each side and the ratio, and their medians."""
    t = Table(title="the stack against the probe, pair by pair (each probe run just before its stack run)",
              title_justify="left", caption_justify="left",
              caption="CPU: of the whole machine, realtime run phase, bus tap included on both sides; p50: torque "
                      "latency, realtime; RTF: lockstep real-time factor; x: stack / probe. -: no figure.")
    t.add_column("pair", overflow="fold")
    for h in ("CPU stack / probe", "x", "p50 stack / probe", "x", "RTF stack / probe", "x"):
        t.add_column(h, justify="right", overflow="fold")

    def row(label: str, get) -> list[str]:
        cells = [label]
        for key, (stack_key, probe_key, _, _) in RATIOS.items():
            unit = FLOOR_TARGETS[probe_key].unit
            r = get(key)
            cells += [f"{value_text(get(stack_key), unit)} / {value_text(get(probe_key), unit)}",
                      "-" if r is None else f"{r:.2f}"]
        return cells

    for p in pairs:
        t.add_row(*row(str(p["pair"]), p.get))
    if len(pairs) > 1:
        def med(key: str) -> float | None:
            have = [p[key] for p in pairs if p.get(key) is not None]
            return statistics.median(have) if have else None

        t.add_row(*row("median", med))
    return t


def probe_text(run: ProbeRun) -> str:
    why = run.failure
    wall = f"; wall {run.wall_s:.1f} s" if run.wall_s is not None else ""
    return f"exit {run.rc}{wall}" + (f"; NOT COMPLETE: {why}" if why else "") + f"; {run.out}"
