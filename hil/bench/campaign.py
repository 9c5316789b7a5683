"""`hil bench campaign`: how fast `hil campaign` gets through runs on this machine, on Ray and on a plain pool.

The runs are a campaign's own: specs written into the bench's folder, read by `hil.campaign.runner.prepare`
and turned into tasks by `tasks_for`, run by `hil.campaign.executor` as `hil campaign` runs them. The task
list is fixed: the default config (configs/default.toml: CT3 on T1, lockstep, 1750 cycles), `--runs N`
seeds (run.seed 1..N, default DEFAULT_RUNS) with each engine:

* `simulate`: the one-process reference (`hil simulate`'s code, in the worker);
* `stack`: the 9-process stack, lockstep (`hil run` as a subprocess of the worker, in a private network
  namespace of its own as root). T1 as it is, not a shorter step: every task pays a fixed cost (the
  executor's dispatch, the stack's start-up of 9 processes), and a shorter run would weigh it more than a
  campaign of real runs does; T1 is the run the experiments and most campaigns run.

Each block starts an executor (a local Ray with `num_cpus` W, or `LocalExecutor(jobs=W)`: a
ProcessPoolExecutor), runs W warm-up simulate runs (other seeds) and then the simulate runs and the stack
runs, each engine's runs as one batch, and closes it. The schedule is a palindrome over the same minutes:

    ray-2, local-2, ray-1, local-2, ray-2

so that a drift of this VM's speed (10-50 % from hour to hour) falls on both sides of each comparison alike.

Figures (CAMPAIGN_TARGETS; the keys of `--json`):

* runs per minute, each engine, at 1 worker (ray-1) and at 2 (the two ray-2 blocks pooled): a batch's N
  runs / the time from its submission to its last row. Start-up is excluded: the warm-up runs have
  started the executor, its workers and their imports before a batch is submitted;
* Ray's overhead per run against the pool, each engine: Ray's time per run / the pool's - 1, at 2 workers,
  the blocks of each pooled (sum of the batches' times / sum of their runs); each round's ratio beside it.
  Target: <= 5 % on the stack runs (the simulate runs' is a reference: their tasks are short);
* the scaling efficiency from 1 to 2 workers, each engine, on Ray: rate at 2 / (2 x rate at 1);
* the time to the first row, Ray and pool: from the executor's start (Ray's start-up included) to the first
  warm-up row (one simulate run of the bench's kind); the mean over the 2-worker blocks, and the start-up
  alone beside it.

A batch with a failed run (an error, a timeout, a bad config) fails its figures' targets and says why. The
specs, every block's rows (`rows.jsonl`: each with its time from the batch's submission) and the JSON stay
in the bench's folder (printed). `--json PATH` writes every figure with its target and verdict as `hil bench
loop --json` does (hil.bench.figures.result_json), the machine (with the CPU busy during each block), and
`blocks` (every block's timings) and `nodes` (where each block's tasks ran).

Hidden, for the tests: `--quick` runs a 0.2 s step (101 cycles) instead of T1 with both engines, and one
round only (ray-2, local-2, ray-1): the same figures, of little worth, in well under a minute.

Nothing here asserts a speed: on a shared 2-core VM the machine decides these figures as much as the code.
"""

from __future__ import annotations

import json
import statistics
import sys
import tempfile
import time
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from rich.console import Console
from rich.table import Table

from hil.bench.figures import Figure, Target, figure, figures_table, pc_text, result_json
from hil.bench.machine import busy_between, cpu_times, la_text, loadavg, machine_info, machine_text

DEFAULT_RUNS = 4  # per engine and block: the whole bench about 2 minutes on an idle 2-core machine
ENGINES = ("simulate", "stack")
WORKERS = (1, 2)
TIMEOUT_S = 300.0  # one run (T1 takes 2-5 s; a run past this is a failed row)
WARM_SEED = 1000  # the warm-up runs' seeds: 1000, 1001, ... (the measured runs' are 1..N)
SCHEDULE = (("ray", 2), ("local", 2), ("ray", 1), ("local", 2), ("ray", 2))
QUICK_SCHEDULE = SCHEDULE[:3]
QUICK_STEP_S = 0.2
BUSY_WARN = 0.25  # other jobs this busy before the runs: say the figures are not to be trusted

OVERHEAD_TARGET = 0.05
RATE_UNIT = "runs/min"
FRACTION = "fraction of time per run"
CAMPAIGN_TARGETS: dict[str, Target] = {
    "campaign_simulate_runs_per_min_1": Target(None, None, "(reference)", RATE_UNIT),
    "campaign_simulate_runs_per_min_2": Target(None, None, "(reference)", RATE_UNIT),
    "campaign_stack_runs_per_min_1": Target(None, None, "(reference)", RATE_UNIT),
    "campaign_stack_runs_per_min_2": Target(None, None, "(reference)", RATE_UNIT),
    "campaign_ray_overhead_simulate": Target(None, None, "(reference: the target is on stack runs)", FRACTION),
    "campaign_ray_overhead_stack": Target("<=", OVERHEAD_TARGET, "<= 5% (Ray's time per run / the pool's - 1)",
                                          FRACTION),
    "campaign_scaling_simulate": Target(None, None, "(reference: 100% = twice the runs)", "fraction of ideal"),
    "campaign_scaling_stack": Target(None, None, "(reference: 100% = twice the runs)", "fraction of ideal"),
    "campaign_first_row_s_ray": Target(None, None, "(reference)", "s"),
    "campaign_first_row_s_local": Target(None, None, "(reference)", "s"),
}

CAPTION = (
    "runs/min: a batch's runs / its submission to its last row, every worker warm (start-up excluded); at 2 "
    "workers the ray-2 blocks pooled. Ray's overhead: Ray's time per run / the process pool's - 1, 2 workers, "
    "blocks interleaved (ray, local, ..., local, ray). Scaling: the rate at 2 workers / (2 x the rate at 1), "
    "Ray. First row: the executor's start (Ray's start-up included) to the first row, one simulate run; "
    "the mean of the 2-worker blocks. task: a run's own time inside its worker (row wall_s).")


# --- what a block measured ---------------------------------------------------------------------------


@dataclass
class Batch:
    """One engine's runs through a warm executor: when each row came, from the batch's submission."""

    engine: str
    workers: int
    row_s: list[float]  # each row's time after the submission, in the order they came
    rows: list[dict[str, Any]] = field(default_factory=list)

    @property
    def n(self) -> int:
        return len(self.row_s)

    @property
    def span_s(self) -> float | None:
        return max(self.row_s) if self.row_s else None

    @property
    def rate(self) -> float | None:
        """Runs per minute."""
        return rate_per_min(self.n, self.span_s)

    @property
    def mean_task_s(self) -> float | None:
        """A run's own time in its worker (row wall_s), the mean."""
        walls = [r["wall_s"] for r in self.rows if isinstance(r.get("wall_s"), (int, float))]
        return statistics.fmean(walls) if walls else None

    @property
    def beyond_task_s(self) -> float | None:
        """Per run, the executor's time beyond the task's own: span x workers / runs - the mean task time
        (dispatch, results, a worker idle at the tail)."""
        if self.span_s is None or self.mean_task_s is None or not self.n:
            return None
        return self.span_s * self.workers / self.n - self.mean_task_s

    @property
    def failures(self) -> list[str]:
        from hil.campaign.task import failed

        return [f"{r.get('run_id')}: {r.get('error') or r.get('reason') or 'status ' + str(r.get('status'))}"
                for r in self.rows if failed(r)]

    def record(self) -> dict[str, Any]:
        return {"engine": self.engine, "runs": self.n, "span_s": self.span_s, "runs_per_min": self.rate,
                "mean_task_s": self.mean_task_s, "beyond_task_s": self.beyond_task_s, "row_s": self.row_s,
                "failures": self.failures}


@dataclass
class Block:
    """One executor, started, warmed, its batches run, closed."""

    name: str  # "ray-2 #1", "local-2 #2", "ray-1"
    executor: str  # "ray" | "local"
    workers: int
    startup_s: float | None = None  # the executor's construction (Ray's start-up)
    first_row_s: float | None = None  # construction start to the first warm-up row
    first_task_s: float | None = None  # that row's own wall_s
    batches: dict[str, Batch] = field(default_factory=dict)
    error: str | None = None  # the executor failed (it did not start, a batch raised)
    busy: float | None = None  # the machine's CPU busy over the block
    wall_s: float | None = None
    nodes: list[dict[str, Any]] = field(default_factory=list)
    warm_failures: list[str] = field(default_factory=list)

    def record(self) -> dict[str, Any]:
        return {"name": self.name, "executor": self.executor, "workers": self.workers, "startup_s": self.startup_s,
                "first_row_s": self.first_row_s, "first_task_s": self.first_task_s, "error": self.error,
                "cpu_busy": self.busy, "wall_s": self.wall_s, "warm_failures": self.warm_failures,
                "batches": {e: b.record() for e, b in self.batches.items()}}


# --- the arithmetic ------------------------------------------------------------------------------------


def rate_per_min(n: int, span_s: float | None) -> float | None:
    if not n or span_s is None or span_s <= 0:
        return None
    return n / span_s * 60.0


def pooled(batches: Iterable[Batch]) -> tuple[int, float] | None:
    """The batches' runs and their summed times (None if none ran)."""
    bs = [b for b in batches if b.n and b.span_s]
    if not bs:
        return None
    return sum(b.n for b in bs), sum(b.span_s for b in bs)  # type: ignore[misc]


def pooled_rate(batches: Iterable[Batch]) -> float | None:
    p = pooled(batches)
    return None if p is None else rate_per_min(*p)


def time_per_run(batches: Iterable[Batch]) -> float | None:
    p = pooled(batches)
    return None if p is None else p[1] / p[0]


def overhead(ray: Iterable[Batch], local: Iterable[Batch]) -> float | None:
    """Ray's time per run / the pool's - 1 (each side's batches pooled)."""
    a, b = time_per_run(ray), time_per_run(local)
    if a is None or b is None or b <= 0:
        return None
    return a / b - 1.0


def scaling(rate_1: float | None, rate_2: float | None, workers: int = 2) -> float | None:
    """rate at `workers` / (workers x the rate at 1): 1.0 is perfect."""
    if rate_1 is None or rate_2 is None or rate_1 <= 0:
        return None
    return rate_2 / (workers * rate_1)


def mean(values: Iterable[float | None]) -> float | None:
    have = [v for v in values if v is not None]
    return statistics.fmean(have) if have else None


# --- the figures ---------------------------------------------------------------------------------------


def blocks_of(blocks: list[Block], executor: str, workers: int) -> list[Block]:
    return [b for b in blocks if b.executor == executor and b.workers == workers]


def batches_of(blocks: list[Block], engine: str) -> list[Batch]:
    return [b.batches[engine] for b in blocks if engine in b.batches]


def _failure(blocks: list[Block], engines: Iterable[str]) -> str | None:
    """Why the figures of these blocks' batches of these engines are not to be judged: a failed run, a
    block that did not complete."""
    out = []
    for blk in blocks:
        if blk.error:
            out.append(f"{blk.name}: {blk.error}")
        for e in engines:
            if e not in blk.batches and not blk.error:
                out.append(f"{blk.name}: no {e} runs")
            elif e in blk.batches and blk.batches[e].failures:
                out.append(f"{blk.name}: {len(blk.batches[e].failures)} {e} run(s) failed")  # which: in blocks
    return "; ".join(out) or None


def _fig(key: str, label: str, value: float | None, text: str, failed: str | None) -> Figure:
    t = CAMPAIGN_TARGETS[key]
    if t.op is None:  # no verdict to fail: the failure is the note
        return figure(key, label, value, text, target=t, why=failed or "")
    return figure(key, label, value, text, target=t, failed=failed)


def _s(v: float | None, digits: int = 2) -> str:
    return "-" if v is None else f"{v:.{digits}f} s"


def _rate_text(v: float | None) -> str:
    return "-" if v is None else f"{v:.1f} runs/min"


def evaluate(blocks: list[Block]) -> list[Figure]:
    """Every figure of the blocks (CAMPAIGN_TARGETS, in order)."""
    figs: list[Figure] = []
    ray1, ray2, loc2 = blocks_of(blocks, "ray", 1), blocks_of(blocks, "ray", 2), blocks_of(blocks, "local", 2)
    rates: dict[tuple[str, int], float | None] = {}
    for engine in ENGINES:
        for w, bl in ((1, ray1), (2, ray2)):
            bs = batches_of(bl, engine)
            p = pooled(bs)
            r = rates[engine, w] = pooled_rate(bs)
            task = mean(b.mean_task_s for b in bs)
            over = f" over {len(bs)} blocks" if len(bs) > 1 else ""
            text = ("no runs" if p is None else
                    f"{_rate_text(r)}: {p[0]} runs in {p[1]:.1f} s{over}; task {_s(task)} mean")
            figs.append(_fig(f"campaign_{engine}_runs_per_min_{w}", f"{engine}: runs per minute, Ray, {w} "
                             f"worker{'s' if w > 1 else ''}", r, text, _failure(bl, [engine])))
    for engine in ENGINES:
        rb, lb = batches_of(ray2, engine), batches_of(loc2, engine)
        v = overhead(rb, lb)
        rounds = [overhead([a], [b]) for a, b in zip(rb, lb, strict=False)] if len(rb) > 1 else []
        text = (f"{pc_text(v, 1)}: Ray {_s(time_per_run(rb))} per run, the pool {_s(time_per_run(lb))} "
                f"(2 workers, {len(rb)} + {len(lb)} blocks)" if v is not None else "-")
        if rounds:
            text += "; each ray-2 block against the local-2 block beside it: " + ", ".join(pc_text(x, 1)
                                                                                          for x in rounds)
        f = _fig(f"campaign_ray_overhead_{engine}", f"{engine}: Ray's overhead per run against a process pool",
                 v, text, _failure(ray2 + loc2, [engine]))
        f.extra["rounds"] = rounds
        figs.append(f)
    for engine in ENGINES:
        r1, r2 = rates[engine, 1], rates[engine, 2]
        v = scaling(r1, r2)
        text = (f"{pc_text(v, 0)}: {_rate_text(r2)} at 2 workers / (2 x {_rate_text(r1)} at 1)"
                if v is not None else "-")
        figs.append(_fig(f"campaign_scaling_{engine}", f"{engine}: scaling efficiency, 1 to 2 workers (Ray)", v,
                         text, _failure(ray1 + ray2, [engine])))
    for kind, bl, who in (("ray", ray2, "Ray"), ("local", loc2, "the process pool")):
        firsts = [b.first_row_s for b in bl if b.first_row_s is not None]
        v = mean(firsts)
        text = "-"
        if v is not None:
            text = (f"{_s(v)}: start-up {_s(mean(b.startup_s for b in bl))}, then a simulate run "
                    f"({_s(mean(b.first_task_s for b in bl))} in the worker)")
            if len(firsts) > 1:
                text += f"; the mean of {len(firsts)} blocks, {min(firsts):.2f} to {max(firsts):.2f} s"
        errs = "; ".join([*(f"{b.name}: {b.error}" for b in bl if b.error and b.first_row_s is None),
                          *(f"{b.name}: warm-up run failed ({b.warm_failures[0]})" for b in bl if b.warm_failures)]
                         ) or None
        f = _fig(f"campaign_first_row_s_{kind}", f"time to the first row, {who} (2 workers)", v, text, errs)
        f.extra["blocks"] = firsts
        figs.append(f)
    return figs


# --- running the blocks ------------------------------------------------------------------------------


def check_runs(runs: int) -> int:
    if runs < 1:
        raise ValueError(f"--runs {runs}: must be at least 1")
    return runs


def write_specs(root: Path, runs: int, quick: bool) -> dict[str, Path]:
    """The bench's campaign specs (simulate, stack, the warm-up): `hil campaign SPEC` reads them as they are."""
    from hil.config import CONFIGS

    base = (CONFIGS / "default.toml").as_posix()
    axes = (f'[axes]\n"run.trajectory" = ["step"]\n"trajectory.step_duration_s" = [{QUICK_STEP_S}]\n'
            if quick else "")
    seeds = list(range(1, runs + 1))
    paths = {}
    for name, engine, sd in (("simulate", "simulate", seeds), ("stack", "stack", seeds),
                             ("warm", "simulate", [WARM_SEED + k for k in range(max(WORKERS))])):
        p = root / f"{name}.toml"
        # One CPU a task, stack runs too (a campaign's default asks two for a stack): W workers are then W
        # runs at once on Ray as in the pool, and the two are compared at the same concurrency.
        p.write_text(f'base = "{base}"\nengine = "{engine}"\nseeds = {sd}\nkeep = "none"\n'
                     f"timeout_s = {TIMEOUT_S}\nstack_cpus = 1.0\n{axes}")
        paths[name] = p
    return paths


def bench_tasks(specs: dict[str, Path]) -> dict[str, list[Any]]:
    from hil.campaign.runner import prepare, tasks_for

    out = {}
    for name, path in specs.items():
        spec, _, runs, metrics = prepare(path)
        out[name] = tasks_for(spec, runs, metrics)
    return out


def run_block(name: str, executor: str, workers: int, tasks: dict[str, list[Any]], journal: Any) -> Block:
    """Start the executor, warm it (`workers` simulate runs; the first row's time), run each engine's batch,
    close it."""
    from hil.campaign.executor import make_executor
    from hil.campaign.task import failed

    blk = Block(name, executor, workers)
    busy0 = cpu_times()
    t0 = time.monotonic()
    ex = None
    try:
        ex = make_executor(executor, None, workers)
        blk.startup_s = time.monotonic() - t0
        blk.nodes = ex.nodes()
        for row in ex.run(tasks["warm"][:workers]):
            if blk.first_row_s is None:
                blk.first_row_s, blk.first_task_s = time.monotonic() - t0, row.get("wall_s")
            if failed(row):
                blk.warm_failures.append(f"{row.get('run_id')}: {row.get('error') or row.get('reason')}")
        for engine in ENGINES:
            batch = Batch(engine, workers, [])
            t_sub = time.monotonic()
            for row in ex.run(tasks[engine]):
                batch.row_s.append(time.monotonic() - t_sub)
                row.pop("folder", None)
                batch.rows.append(row)
                journal.write(json.dumps({"block": name, "batch": engine, "t_s": batch.row_s[-1], **row},
                                         default=str) + "\n")
            blk.batches[engine] = batch
    except Exception as exc:  # an executor that would not start, or broke: the block's error, the bench goes on
        blk.error = f"{type(exc).__name__}: {exc}"
    finally:
        if ex is not None:
            ex.close()
        journal.flush()
        blk.wall_s = time.monotonic() - t0
        blk.busy = busy_between(busy0, cpu_times())
    return blk


def schedule(quick: bool) -> list[tuple[str, str, int]]:
    """(block name, executor, workers) in the order they run."""
    out, seen = [], {}
    plan = QUICK_SCHEDULE if quick else SCHEDULE
    for ex, w in plan:
        k = seen[ex, w] = seen.get((ex, w), 0) + 1
        many = sum(1 for p in plan if p == (ex, w)) > 1
        out.append((f"{ex}-{w}" + (f" #{k}" if many else ""), ex, w))
    return out


# --- printing ------------------------------------------------------------------------------------------


def blocks_table(blocks: list[Block]) -> Table:
    t = Table(title="block by block, in the order run", title_justify="left", expand=True)
    for col, ratio in (("block", 4), ("start-up / first row", 5), ("simulate: runs/min (task, beyond)", 7),
                       ("stack: runs/min (task, beyond)", 7), ("CPU busy", 3)):
        t.add_column(col, overflow="fold", ratio=ratio)

    def cell(b: Batch | None) -> str:
        if b is None:
            return "-"
        bad = f"; {len(b.failures)} failed" if b.failures else ""
        return (f"{b.rate:.1f} ({b.n} in {b.span_s:.1f} s; task {_s(b.mean_task_s)}, beyond "
                f"{_s(b.beyond_task_s)}){bad}" if b.rate is not None else f"-{bad}")

    for blk in blocks:
        first = f"{_s(blk.startup_s)} / {_s(blk.first_row_s)}"
        if blk.error:
            first += f"; {blk.error}"
        t.add_row(blk.name, first, cell(blk.batches.get("simulate")), cell(blk.batches.get("stack")),
                  pc_text(blk.busy))
    t.caption = ("beyond: per run, the batch's time x workers / runs - the task's own time (dispatch, results, "
                 "a worker idle at the tail)")
    t.caption_justify = "left"
    return t


def print_results(con: Console, title: str, figs: list[Figure], blocks: list[Block]) -> None:
    t = figures_table(figs, title)
    t.caption = CAPTION
    con.print(t)
    con.print(blocks_table(blocks))


def main(json_path: str | Path | None = None, runs: int = DEFAULT_RUNS, quick: bool = False,
         console: Console | None = None) -> int:
    check_runs(runs)
    con = console or (Console() if sys.stdout.isatty() else Console(width=100))
    t_begin = time.monotonic()
    from hil.bus.netns import enter_private_netns
    from hil.campaign.executor import ray_env

    isolated = enter_private_netns()  # before any thread (Ray's) starts; Ray and every run inherit it
    ray_env()
    root = Path(tempfile.mkdtemp(prefix="hil-bench-campaign-"))
    specs = write_specs(root, runs, quick)
    tasks = bench_tasks(specs)
    machine = machine_info()
    con.print(machine_text(machine))
    if (machine.get("cpu_busy_before") or 0.0) > BUSY_WARN:
        con.print(f"[yellow]the machine was {pc_text(machine['cpu_busy_before'])} busy before the runs (other "
                  f"jobs): these figures are the machine's as much as the code's[/]")
    run_kind = f"a {QUICK_STEP_S:g} s step (--quick)" if quick else "CT3 on T1 (configs/default.toml)"
    plan = schedule(quick)
    net = "private network namespace" if isolated else "ordinary namespace, 127.0.0.1"
    con.print(f"runs in {root} ({net}); {run_kind}, {runs} run(s) of each engine per block, stack lockstep; "
              f"blocks: {', '.join(n for n, _, _ in plan)}")
    blocks: list[Block] = []
    with open(root / "rows.jsonl", "w") as journal:
        for k, (name, ex, w) in enumerate(plan, 1):
            what = f"a local Ray, num_cpus {w}" if ex == "ray" else f"a process pool, jobs {w}"
            con.print(f"block {k} of {len(plan)}: {name} ({what}) ...")
            blk = run_block(name, ex, w, tasks, journal)
            if blk.error:
                con.print(f"[red]{name}: {blk.error}[/]")
            blocks.append(blk)
    figs = evaluate(blocks)
    print_results(con, f"hil bench campaign: {run_kind}, {runs} run(s) per engine and block, Ray {_ray_version()} "
                       "against a process pool", figs, blocks)
    machine["loadavg_after"] = loadavg()
    machine["cpu_busy_during"] = {b.name: b.busy for b in blocks}
    extra = {"runs_per_block": runs, "quick": quick, "trajectory": "step" if quick else "T1",
             "step_duration_s": QUICK_STEP_S if quick else None, "isolated": isolated,
             "ray_version": _ray_version(), "schedule": [n for n, _, _ in plan], "specs": {k: str(p) for k, p in
                                                                                        specs.items()},
             "rows": str(root / "rows.jsonl"), "blocks": [b.record() for b in blocks]}
    con.print(f"load average after: {la_text(machine['loadavg_after'])}; bench wall "
              f"{time.monotonic() - t_begin:.1f} s; specs and rows kept in {root}")
    if json_path is not None:
        path = Path(json_path)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + ".tmp")
        doc = result_json(figs, machine, {b.name: b.nodes for b in blocks}, extra)
        tmp.write_text(json.dumps(doc, indent=2, default=float) + "\n")
        tmp.replace(path)
        con.print(f"wrote {path}")
    return 0


def _ray_version() -> str:
    try:
        from importlib.metadata import version

        return version("ray")
    except Exception:
        return "unknown"
