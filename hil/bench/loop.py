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

This module runs the benchmarks in order and prints them; each has its own: `hil.bench.runs` (one `hil
run` subprocess and its record), `hil.bench.cyclictest`, `hil.bench.realtime` (with the per-node table),
`hil.bench.lockstep`, `hil.bench.rerun`, `hil.bench.load`; under them all `hil.bench.figures` (targets,
verdicts, the figures table, the JSON) and `hil.bench.machine`.
"""

from __future__ import annotations

import json
import sys
import tempfile
import time
from pathlib import Path

from rich.console import Console

from hil.bench.cyclictest import CyclicResult, Cyclictest, cyclictest_policy, find_cyclictest
from hil.bench.figures import Figure, figures_table, result_json, us_text
from hil.bench.load import cpu_hog, loaded_figures
from hil.bench.lockstep import lockstep_figures
from hil.bench.machine import la_text, loadavg, machine_info, machine_text
from hil.bench.realtime import node_figures, node_table, realtime_figures, worst_joint_wake
from hil.bench.rerun import rerun_figures
from hil.bench.runs import BENCH_PORTS, StackRun, bench_config, exit_text, run_hil, write_bench_config


def evaluate(rt: StackRun | None, ls: StackRun | None, lo: StackRun | None, cyc: CyclicResult | None,
             cyc_note: str, policy: dict | None, ncpu: int) -> list[Figure]:
    """Every figure of the runs, judged; the loaded ones only if there was a loaded run."""
    figs = realtime_figures(rt, cyc, cyc_note, policy, ncpu)
    figs += lockstep_figures(ls, rt)
    if lo is not None:
        figs += loaded_figures(lo, ncpu)
    return figs


def print_results(con: Console, title: str, figs: list[Figure], nodes: dict[str, dict],
                  runs: dict[str, StackRun | None]) -> None:
    wake = worst_joint_wake(nodes)
    extra_rows = [("realtime: joint controllers' wake lateness, worst of 6 (not their recorded lateness: 0)",
                   f"p50 {us_text(wake['p50'])} / p99 {us_text(wake['p99'])} us")]
    con.print(figures_table(figs, title, extra_rows))
    for name, r in runs.items():
        if r is not None:
            con.print(f"{name} run: {exit_text(r)}")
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
    con.print(f"load average after: {la_text(machine['loadavg_after'])}; "
              f"bench wall {time.monotonic() - t_begin:.1f} s; runs kept in {root}")
    if json_path is not None:
        path = Path(json_path)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + ".tmp")
        tmp.write_text(json.dumps(result_json(figs, machine, nodes, extra), indent=2, default=float) + "\n")
        tmp.replace(path)
        con.print(f"wrote {path}")
    return 0
