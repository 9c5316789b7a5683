"""`hil campaign SPEC`: expand the spec, run every run on the executor, keep every row, write the report.

DIR (default runs/campaign-NAME) holds:

* `campaign.json`: the spec as read, its hash, the engine, the run count, the executor's nodes;
* `plan.jsonl`: every run of the spec (id, point, seed, axis values, effective config), written first;
* `rows.jsonl` and `results.parquet`: one row per finished run (hil.campaign.table);
* `runs/RUN_ID/`: the folders `keep` asks for; `report.md` and its figures (hil.campaign.report).

Everything the spec can get wrong is checked before the first run: a bad spec exits 2 naming the key. A
run's own failure is its row. Ctrl-C cancels what is running and keeps every row already done; `--resume`
runs the rest.
"""

from __future__ import annotations

import hashlib
import json
import signal
import time
from pathlib import Path
from typing import Any

from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

from hil.campaign import table
from hil.campaign.expand import Run, expand
from hil.campaign.metrics import check_paths
from hil.campaign.spec import DEFAULT_METRICS, CampaignSpec, load_spec
from hil.campaign.task import Task, failed, untar
from hil.config import RunConfig, load_config
from hil.errors import ConfigError

EXIT_INTERRUPTED = 130
DRY_RUN_SHOWN = 3


def prepare(spec_path: str | Path, engine: str | None = None) -> tuple[CampaignSpec, RunConfig, list[Run], list[str]]:
    """The spec, its base config, its runs and the metric paths it keeps: everything checked."""
    spec = load_spec(spec_path)
    if engine is not None:
        if engine not in ("simulate", "stack"):
            raise ConfigError("--engine", f"{engine!r}: simulate or stack")
        spec = spec.model_copy(update={"engine": engine})
    base = load_config(spec.base_path)
    runs = expand(spec, base)
    metrics = check_metrics(spec, base, runs)
    return spec, base, runs, metrics


def reference_summary(base: RunConfig) -> dict[str, Any]:
    """A summary.json of the base config's kind, for checking metric paths: the reference simulation of a
    20 ms step (a summary's keys do not depend on the trajectory; faults are checked apart)."""
    from hil.sim.reference import exit_record, simulate

    cfg = base.model_copy(update={"faults": []}).with_overrides(
        run={"trajectory": "step", "mode": "lockstep"}, trajectory={"step_duration_s": 0.02})
    tr = simulate(cfg)
    s = tr.summary()
    s["nodes"] = list(tr.nodes.values())
    s["exit"] = exit_record(s)
    return s


def check_metrics(spec: CampaignSpec, base: RunConfig, runs: list[Run]) -> list[str]:
    from hil.stack.common import STACK_SUMMARY_KEYS

    extra = STACK_SUMMARY_KEYS if spec.engine == "stack" else frozenset()
    any_faults = any(r.config.get("faults") for r in runs)
    # The default paths into `faults` are dropped where no run has a fault; a path the user asked for is checked.
    defaults = () if "metrics" in spec.model_fields_set else DEFAULT_METRICS
    return check_paths(spec.metrics, reference_summary(base), extra_top=frozenset(extra), any_faults=any_faults,
                       defaults=defaults)


def spec_hash(spec: CampaignSpec) -> str:
    raw = spec.model_dump(mode="json")
    return hashlib.sha1(json.dumps(raw, sort_keys=True, default=str).encode()).hexdigest()[:16]


def tasks_for(spec: CampaignSpec, runs: list[Run], metrics: list[str]) -> list[Task]:
    cpus = spec.stack_cpus if spec.engine == "stack" else spec.simulate_cpus
    return [Task(run_id=r.run_id, config=r.config, engine=spec.engine, metrics=tuple(metrics),
                 timeout_s=spec.timeout_s, keep=spec.keep, cpus=cpus,
                 extra={"point": r.point, "seed": r.seed, **r.labels}) for r in runs]


def dry_run(spec: CampaignSpec, base: RunConfig, runs: list[Run], metrics: list[str]) -> int:
    """The count and the first runs' effective configs, as the keys where each differs from the base (stdout)."""
    points = len({r.point for r in runs})
    print(f"campaign: {len(runs)} run(s): {points} point(s) x {len(spec.seed_list)} seed(s), engine "
          f"{spec.engine}, base {spec.base_path}")
    print(f"metrics: {', '.join(metrics)}")
    base_raw = base.model_dump(mode="json")
    for r in runs[:DRY_RUN_SHOWN]:
        print(f"run {r.run_id} (point {r.point}, seed {r.seed}), against the base: "
              + json.dumps(_diff(base_raw, r.config), sort_keys=True))
    if len(runs) > DRY_RUN_SHOWN:
        print(f"... and {len(runs) - DRY_RUN_SHOWN} more")
    return 0


def _diff(a: Any, b: Any, prefix: str = "") -> dict[str, Any]:
    """The dotted keys where b differs from a."""
    if isinstance(a, dict) and isinstance(b, dict):
        out: dict[str, Any] = {}
        for k in sorted(set(a) | set(b)):
            if k == "base_dir":
                continue
            out.update(_diff(a.get(k), b.get(k), f"{prefix}{k}."))
        return out
    return {} if a == b else {prefix.rstrip("."): b}


def run_campaign(spec_path: str | Path, out: str | Path | None = None, *, address: str | None = None,
                 engine: str | None = None, resume: bool = False, dry: bool = False, executor: str = "ray",
                 jobs: int | None = None, console: Console | None = None) -> int:
    console = console or Console(stderr=True)
    spec, base, runs, metrics = prepare(spec_path, engine)
    if dry:
        return dry_run(spec, base, runs, metrics)
    out = Path(out) if out is not None else Path("runs") / f"campaign-{Path(spec_path).stem}"
    digest = spec_hash(spec)
    rows = _check_out(out, digest, resume)
    out.mkdir(parents=True, exist_ok=True)
    axes = list(spec.axes)
    done = {r["run_id"] for r in rows}
    todo = [t for t in tasks_for(spec, runs, metrics) if t.run_id not in done]
    if not (out / table.PLAN).exists():
        with open(out / table.PLAN, "w") as fh:
            for r in runs:
                fh.write(json.dumps(r.plan_row()) + "\n")
    from hil.campaign.executor import make_executor

    ex = make_executor(executor, address, jobs)
    _write_campaign(out, spec, spec_path, digest, len(runs), ex)
    journal = table.Journal(out, rows, axes)
    # Ctrl-C is how a campaign is stopped (every finished row kept): take it even where this process was
    # started with SIGINT ignored (a background job of a shell, a test runner's worker).
    old_sigint = signal.signal(signal.SIGINT, signal.default_int_handler)
    n_failed = sum(failed(r) for r in rows)
    interrupted = False
    columns = (TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
               TextColumn("[red]{task.fields[failed]} failed[/]"), TextColumn("{task.fields[rate]} runs/min"),
               TimeElapsedColumn(), TextColumn("left"), TimeRemainingColumn())
    try:
        with Progress(*columns, console=console) as bar:
            task_id = bar.add_task(f"campaign {Path(spec_path).stem} ({ex.name}, {spec.engine})", total=len(runs),
                                   completed=len(rows), failed=n_failed, rate="-")
            t_first = None
            for i, row in enumerate(ex.run(todo), start=1):
                t_first = t_first or time.monotonic()
                data = row.pop("folder", None)
                if data is not None:
                    untar(data, out / "runs" / row["run_id"])
                    row["folder"] = f"runs/{row['run_id']}"
                journal.append(row)
                n_failed += failed(row)
                # Runs per minute since the first row (not counting Ray's start-up and the workers' imports).
                rate = "-" if i < 5 else f"{(i - 1) / max(time.monotonic() - t_first, 1e-9) * 60.0:.0f}"
                bar.update(task_id, advance=1, failed=n_failed, rate=rate)
    except KeyboardInterrupt:
        interrupted = True
    finally:
        try:
            ex.close()
        except KeyboardInterrupt:  # a second Ctrl-C while the runs stop: the rows are kept all the same
            interrupted = True
        finally:
            journal.close()
            signal.signal(signal.SIGINT, old_sigint)
    rows = journal.rows
    n_stopped = sum(r.get("status") == 1 and not failed(r) for r in rows)
    console.print(f"campaign: {len(rows)} of {len(runs)} run(s) recorded in {out / table.TABLE}: "
                  f"{sum(failed(r) for r in rows)} failed (could not run: an error, a timeout, a bad config), "
                  f"{n_stopped} stopped by their own safety chain (exit status 1)")
    if interrupted:
        console.print(f"campaign: interrupted; every finished row is kept: --resume to run the other "
                      f"{len(runs) - len(rows)}")
        return EXIT_INTERRUPTED
    from hil.campaign.report import write_report

    try:
        report = write_report(out, spec, runs, rows, metrics)
    except Exception as exc:  # a report that cannot be drawn loses nothing: the table is complete
        console.print(f"campaign: the report failed ({type(exc).__name__}: {exc}); every row is in "
                      f"{out / table.TABLE}")
        return 1
    console.print(f"campaign: wrote {report}")
    return 0


def _check_out(out: Path, digest: str, resume: bool) -> list[dict[str, Any]]:
    """What DIR already holds: nothing (a new campaign), or with --resume the rows of this same spec."""
    rows = table.read_journal(out)
    have = (out / table.CAMPAIGN).exists() or rows
    if not resume:
        if have:
            raise ConfigError("--out", f"{out} holds a campaign already ({len(rows)} row(s)): --resume to go on "
                                       "with it, or another --out (nothing recorded is overwritten)")
        return []
    if not have:
        return []
    try:
        recorded = json.loads((out / table.CAMPAIGN).read_text()).get("spec_hash")
    except (OSError, json.JSONDecodeError):
        recorded = None
    if recorded is not None and recorded != digest:
        raise ConfigError("--resume", f"{out} holds a campaign of another spec (hash {recorded}, this one "
                                      f"{digest}): resume it with its own spec, or another --out")
    return rows


def _write_campaign(out: Path, spec: CampaignSpec, spec_path: str | Path, digest: str, n: int, ex: Any) -> None:
    rec = {"spec": str(Path(spec_path).resolve()), "spec_hash": digest, "engine": spec.engine, "runs": n,
           "executor": ex.name, "nodes": ex.nodes(), "spec_as_read": spec.model_dump(mode="json")}
    (out / table.CAMPAIGN).write_text(json.dumps(rec, indent=1, default=str) + "\n")


def show(out: str | Path, run_id: str) -> dict[str, Any]:
    """The effective config of one run of the campaign in DIR (from its plan): `hil run` it alone."""
    out = Path(out)
    plan = out / table.PLAN
    if not plan.exists():
        raise ConfigError("DIR", f"{out} holds no campaign (no {table.PLAN})")
    for line in plan.read_text().splitlines():
        r = json.loads(line)
        if r["run_id"] == run_id:
            return r["config"]
    raise ConfigError("RUN_ID", f"no run {run_id!r} in {plan}")
