"""What every experiment shares: its runs (through the stack, two at once), its figures, its record.

An experiment is a module with `run(ctx: Context) -> Outcome`. It asks `ctx.run_many` for the runs it
needs, each a validated `RunConfig`; the framework runs them (lockstep, through the full multi-process
stack, `hil run` as the user would, each on its own bus port pair so that concurrent runs never share
a bus; or, with `--engine simulate`, the one-process reference), shows a progress bar, and, once the
experiment returns, writes `out/results.json` and `out/report.md` and prints where they are.

Lockstep results do not depend on speed, so independent runs may overlap: `jobs` at once (2 on the
2-core machines this runs on; more only slows each).
"""

from __future__ import annotations

import hashlib
import json
import os
import queue
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Collection
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, SpinnerColumn, TextColumn, TimeElapsedColumn

from hil.config import RunConfig, dump_config, parse_config
from hil.sim import trace

ENGINES = ("stack", "simulate")
RERUN_MODES = ("figures", "save", "off")
RUN_TIMEOUT_S = 900.0  # one stack run, at most (the stack's own stall watchdog fires long before)
# Bus ports: one pair per concurrent run, from a block of this process's own (so that two experiments
# started side by side outside a private namespace do not meet either); tests give their own base.
PORT_ENV = "HIL_EXPERIMENT_PORT"
_META_KEYS = ("experiment", "engine", "ok", "figures", "runs", "elapsed_s")


@dataclass
class Outcome:
    """What an experiment returns: its numbers (results.json), its Markdown report, its figures, and
    whether it holds (`claims` exits 1 when not)."""

    results: dict[str, Any]
    report: str
    figures: list[Path] = field(default_factory=list)
    ok: bool = True


@dataclass
class Run:
    """One finished run: its folder, its summary.json, its traces.npz (loaded when first asked for)."""

    name: str
    dir: Path
    config: RunConfig
    status: int  # `hil run`'s exit status: 0 complete, 1 stopped on a fault (or a node died), ...
    summary: dict[str, Any]
    _arrays: dict[str, np.ndarray] | None = None

    @property
    def arrays(self) -> dict[str, np.ndarray]:
        if self._arrays is None:
            self._arrays = trace.load(self.dir / trace.TRACES_FILE)
        return self._arrays

    @property
    def faults(self) -> list[dict]:
        """The supervisor's events that stop a run (an e-stop says why): faults (following error, a safe
        state, a lost peer) and, where the safety layer has it, the joint-limit stop."""
        return stop_events(self.summary)

    @property
    def rrd(self) -> Path | None:
        p = self.dir / "run.rrd"
        return p if p.exists() else None


stop_events = trace.stop_events


def overrides(cfg: RunConfig, changes: dict[str, Any]) -> RunConfig:
    """`cfg` with dotted keys changed ({"run.scheme": "IJC3", "bus.ctrl.port": 40000}), validated again."""
    raw = cfg.model_dump(mode="python")
    for key, val in changes.items():
        *path, leaf = key.split(".")
        d = raw
        for p in path:
            d = d.setdefault(p, {})
        d[leaf] = val
    raw["base_dir"] = cfg.base_dir
    return parse_config(raw, source="experiment")


def _key(cfg: RunConfig, engine: str) -> str:
    raw = cfg.model_dump(mode="json")
    raw.pop("bus", None)  # the ports are the framework's, not the run's
    return hashlib.sha1(f"{engine}{json.dumps(raw, sort_keys=True)}".encode()).hexdigest()


class Context:
    """An experiment's view of the framework: where it writes, the loaded config, how runs are run."""

    def __init__(self, out: Path, base: RunConfig, engine: str = "stack", jobs: int = 2,
                 rerun: str | None = None, console: Console | None = None,
                 _shared: dict[str, Any] | None = None) -> None:
        if engine not in ENGINES:
            raise ValueError(f"engine {engine!r}: one of {', '.join(ENGINES)}")
        self.out = Path(out)
        self.base = base
        self.engine = engine
        self.jobs = max(1, int(jobs))
        # Which runs record their run.rrd (hil run --rerun save): "figures", those an experiment draws
        # its figures from (a recording costs a stack run about 1.5 s); "save", every run; "off", none.
        # The reference records none by default (it is the quick look).
        self.rerun = rerun or ("figures" if engine == "stack" else "off")
        if self.rerun not in RERUN_MODES:
            raise ValueError(f"rerun {self.rerun!r}: one of {', '.join(RERUN_MODES)}")
        self.console = console or Console(stderr=True)
        # Shared with sub-experiments (claims): runs already done, outcomes already written.
        self._shared = _shared if _shared is not None else {"runs": {}, "outcomes": {}}
        self.used: dict[str, Run] = {}
        self._record: set[str] = set()
        self.out.mkdir(parents=True, exist_ok=True)

    # -- where things go -------------------------------------------------------------------------

    def figure(self, name: str) -> Path:
        """Where to save a PNG: out/NAME.png."""
        return self.out / f"{name}.png"

    def sub(self, name: str) -> Context:
        """A context for another experiment inside this one (out/NAME), sharing the runs done so far."""
        return Context(self.out / name, self.base, self.engine, self.jobs, self.rerun, self.console, self._shared)

    def experiment(self, name: str) -> tuple[Outcome, Path]:
        """Run experiment NAME into out/NAME (once per invocation) and write its record; its outcome
        and its folder."""
        done = self._shared["outcomes"]
        if name not in done:
            sub = self.sub(name)
            done[name] = (run_experiment(name, sub), sub.out)
        return done[name]

    # -- runs ------------------------------------------------------------------------------------

    def run_many(self, jobs: list[tuple[str, RunConfig]], figures: Collection[str] | None = None) -> dict[str, Run]:
        """Run every (name, config), lockstep, `self.jobs` at once, each in out/runs/NAME/; a run
        whose config was already run in this invocation is not run again. `figures`: the runs the
        experiment draws figures from (recorded under rerun "figures"; default all)."""
        names = [n for n, _ in jobs]
        if len(set(names)) != len(names):
            raise ValueError(f"run names must be distinct: {names}")
        cache: dict[str, Run] = self._shared["runs"]
        result: dict[str, Run] = {}
        todo: list[tuple[str, RunConfig, str]] = []
        self._record = set(names if figures is None else figures)
        for name, cfg in jobs:
            if cfg.run.mode != "lockstep":
                cfg = overrides(cfg, {"run.mode": "lockstep"})
            key = _key(cfg, self.engine)
            if key in cache:
                result[name] = cache[key]
            else:
                todo.append((name, cfg, key))
        if todo:
            fn = self._stack_run if self.engine == "stack" else self._simulate_run
            for name, run in self._with_progress(todo, fn).items():
                result[name] = run
                cache[next(k for n, _, k in todo if n == name)] = run
        result = {n: result[n] for n in names}  # in the order asked for
        self.used.update(result)
        return result

    def _with_progress(self, todo: list[tuple[str, RunConfig, str]],
                       fn: Callable[[str, RunConfig, int], Run]) -> dict[str, Run]:
        slots: queue.Queue[int] = queue.Queue()
        width = self.jobs if self.engine == "stack" else 1
        for s in range(width):
            slots.put(s)
        done: dict[str, Run] = {}
        columns = (SpinnerColumn(), TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
                   TimeElapsedColumn())
        with Progress(*columns, console=self.console, transient=False) as bar:
            total = bar.add_task(f"{self.out.name}: {len(todo)} {self.engine} run(s)", total=len(todo))

            def one(item: tuple[str, RunConfig, str]) -> Run:
                name, cfg, _ = item
                slot = slots.get()
                task = bar.add_task(f"  {name}", total=None)
                try:
                    return fn(name, cfg, slot)
                finally:
                    slots.put(slot)
                    bar.remove_task(task)
                    bar.advance(total)

            with ThreadPoolExecutor(max_workers=width) as pool:
                for (name, _, _), run in zip(todo, pool.map(one, todo), strict=True):
                    done[name] = run
        return done

    def _records(self, name: str) -> bool:
        return self.rerun == "save" or (self.rerun == "figures" and name in self._record)

    def _run_dir(self, name: str) -> Path:
        d = self.out / "runs" / name
        d.mkdir(parents=True, exist_ok=True)
        return d

    def _ports(self, slot: int) -> int:
        base = int(os.environ.get(PORT_ENV, 0)) or 36000 + 8 * (os.getpid() % 500)
        return base + 2 * slot

    def _stack_run(self, name: str, cfg: RunConfig, slot: int) -> Run:
        """`hil run` in a subprocess (the launcher owns its process's signals and niceness), on ports of
        its own."""
        d = self._run_dir(name)
        port = self._ports(slot)
        cfg = overrides(cfg, {"bus.ctrl.port": port, "bus.wiring.port": port + 1})
        path = d.parent / f"{name}.config.json"
        dump_config(cfg, path)
        cmd = [sys.executable, "-m", "hil.cli", "run", str(path), "--out", str(d), "--rerun",
               "save" if self._records(name) else "off"]
        with open(d.parent / f"{name}.log", "w") as log:
            proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
            try:
                rc = proc.wait(timeout=RUN_TIMEOUT_S)
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)  # the launcher's own group: its nodes die with it
                rc = proc.wait()
        s = d / "summary.json"
        summary = json.loads(s.read_text()) if s.exists() else {"complete": False}
        if not (d / trace.TRACES_FILE).exists():
            raise RuntimeError(f"run {name} wrote no traces (exit status {rc}); see {d.parent / (name + '.log')}")
        return Run(name, d, cfg, rc, summary)

    def _simulate_run(self, name: str, cfg: RunConfig, slot: int) -> Run:
        """The one-process reference, bit-identical to the stack in lockstep (tests/test_stack.py)."""
        from hil.sim.reference import run_reference

        d = self._run_dir(name)
        tr, summary = run_reference(cfg, d)
        dump_config(cfg, d / "config.json")
        if self._records(name):
            from hil.viz import session
            from hil.viz.final import record_simulation

            record_simulation(cfg, tr, d, session.new_plan("save", None))
        return Run(name, d, cfg, summary["exit"]["status"], summary, tr.arrays)


def _write_json(path: Path, obj: object) -> None:
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(obj, indent=2, default=_jsonable) + "\n")
    tmp.replace(path)


def _jsonable(x: object) -> object:
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, Path):
        return str(x)
    raise TypeError(f"not JSON: {type(x).__name__}")


def write_outcome(ctx: Context, name: str, outcome: Outcome, elapsed_s: float) -> None:
    """out/results.json (the results, plus the figures' names and the run folders) and out/report.md
    (the report; figures it does not embed itself are appended)."""
    clash = [k for k in _META_KEYS if k in outcome.results]
    if clash:
        raise ValueError(f"experiment {name}: results may not use the keys {clash}")
    rel = {f: os.path.relpath(f, ctx.out) for f in outcome.figures}
    runs = {n: os.path.relpath(r.dir, ctx.out) for n, r in sorted(ctx.used.items())}
    results = {"experiment": name, "engine": ctx.engine, "ok": outcome.ok, **outcome.results,
               "figures": list(rel.values()), "runs": runs, "elapsed_s": round(elapsed_s, 1)}
    _write_json(ctx.out / "results.json", results)
    report = outcome.report.rstrip() + "\n"
    missing = [r for r in rel.values() if f"]({r})" not in report]
    if missing:
        report += "\n## Figures\n\n" + "".join(f"![{Path(r).stem}]({r})\n\n" for r in missing)
    engine = "the full multi-process stack, lockstep" if ctx.engine == "stack" else "the one-process reference"
    report += (f"\n---\n{len(runs)} run(s) on {engine} (folders under `runs/`); "
               f"{elapsed_s:.0f} s. Every number is in `results.json`.\n")
    (ctx.out / "report.md").write_text(f"# hil experiment {name}\n\n{report}")


def run_experiment(name: str, ctx: Context) -> Outcome:
    """Run experiment NAME in ctx, write its record, say where it is."""
    from hil.experiments import load

    module = load(name)
    t0 = time.monotonic()
    outcome: Outcome = module.run(ctx)
    write_outcome(ctx, name, outcome, time.monotonic() - t0)
    ctx.console.print(f"hil experiment {name}: wrote {ctx.out / 'results.json'} and {ctx.out / 'report.md'}"
                      f"{'' if outcome.ok else ' (does NOT hold)'}")
    return outcome


# -- helpers experiments share -----------------------------------------------------------------------

def md_table(header: list[str], rows: list[list[object]]) -> str:
    """A Markdown table; floats as given (format them first); a | inside a cell is escaped."""
    def cell(c: object) -> str:
        return str(c).replace("|", "\\|")

    out = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    out += ["| " + " | ".join(cell(c) for c in r) + " |" for r in rows]
    return "\n".join(out) + "\n"


def pyplot() -> Any:
    """matplotlib's pyplot on the Agg backend (files only, no display)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt
