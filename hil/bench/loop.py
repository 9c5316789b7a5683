"""`hil bench loop`: the 9-process stack's speed on this machine, every figure beside its target.

The stack's runs are started as a user starts them (`hil run CONFIG --out DIR --mode M`, a subprocess),
on the default config (configs/default.toml: CT3 on T1) but on the bench's own bus ports (BENCH_PORTS, in
a config JSON written into the bench's folder), inside a private network namespace when root, so that
the bench can run beside another `hil run`. `--pairs N` pairs of runs (default 3), each: the probe
(`hil.bench.probe`, the same cycle with raw sockets: the floor) in realtime, then

* realtime, with cyclictest beside it (started just before, stopped when `hil run` exits; same period,
  same scheduling class and priority as the supervisor): the dynamics deadline misses, the torque
  latency, the supervisor's release lateness against cyclictest's wake-up latency over the same run
  phase, and the whole stack's CPU share of the machine;

then the probe in lockstep, then

* lockstep, with the bus tap logging: the run phase's real-time factor, the start-up (launch to the
  supervisor's START) and the whole run's wall time as a user sees it.

Each of these figures (the keys of TARGETS) is the median over the pairs: the figure of the median pair
(for an even number of pairs, the lower of the two middle ones), so that its value, its text, its target
(the release lateness's: 3x that pair's cyclictest p99) and its verdict are those of one actual run; any
pair's failed run fails it too. With several pairs its text and JSON add the range (`pairs`, `min`,
`max`). Against the probe (`hil.bench.floor`, FLOOR_TARGETS): the stack's CPU, torque latency p50 and
lockstep real-time factor, each as the median over the pairs of the per-pair ratio stack / probe, beside
the probe's own figures (medians over the pairs) and a table of every pair (`probe_pairs` in the JSON).
The per-node table is the realtime run's of the pair at the median stack CPU. Then, once:

* with `--load`, realtime again beside a CPU hog of the bench's own (one busy loop per CPU at nice 0,
  killed after the run whatever happens): how the scheduling degrades. No target;
* with `--rerun`, realtime and lockstep again with the Rerun recording on (`hil run --rerun save`: the
  monitor process and DIR/run.rrd; the other runs are `--rerun off`), each judged against its run with
  Rerun off in this bench (RERUN_TARGETS, `rerun_` keys; the realtime run at the median stack CPU, the
  lockstep run at the median real-time factor): misses within +0.5 points, the stack's CPU (the
  monitor's included) within +10 % of the machine, lockstep at most 1.3x slower.

Per node (and the bus tap) it shows where the time goes: wake lateness (frame arrival to handling),
execution time, lateness, CPU per cycle in the run phase, and the scheduling each process got.

Targets are printed beside the figures; nothing here asserts them. `--json PATH` writes every figure
under the keys of TARGETS and FLOOR_TARGETS (and the loaded_ and rerun_ ones), with the machine, the
per-node table and every pair. The run folders are kept and printed (pair k > 1: `realtime-k`,
`lockstep-k`, `probe-realtime-k.json`, ...). The bench never installs anything: without cyclictest
(Debian rt-tests) it says so and the figures that need it have no verdict.

This module runs the benchmarks in order and prints them; each has its own: `hil.bench.runs` (one `hil
run` subprocess and its record), `hil.bench.cyclictest`, `hil.bench.realtime` (with the per-node table),
`hil.bench.lockstep`, `hil.bench.floor` (the probe's runs and the ratios), `hil.bench.rerun`,
`hil.bench.load`; under them all `hil.bench.figures` (targets, verdicts, medians, the figures table, the
JSON) and `hil.bench.machine`.
"""

from __future__ import annotations

import json
import sys
import tempfile
import time
from pathlib import Path

from rich.console import Console

from hil.bench.cyclictest import CyclicResult, Cyclictest, cyclictest_policy, find_cyclictest
from hil.bench.figures import Figure, figures_table, median_figure, median_index, result_json, us_text
from hil.bench.floor import (
    DEFAULT_PAIRS,
    Pair,
    ProbeRun,
    floor_figures,
    pair_record,
    pairs_table,
    probe_text,
    run_probe,
)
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


def evaluate_pairs(pairs: list[Pair], lo: StackRun | None, policy: dict | None,
                   ncpu: int) -> tuple[list[Figure], list[dict[str, Figure]], list[dict]]:
    """Every figure of the pairs and the loaded run: the pairs' medians (TARGETS), against the probe
    (FLOOR_TARGETS), the loaded ones. Also each pair's own figures, and each pair's record against the probe."""
    per = [{f.key: f for f in evaluate(p.rt, p.ls, None, p.cyc, p.cyc_note, policy, ncpu)} for p in pairs]
    figs = [median_figure([d[k] for d in per]) for k in per[0]]
    records = [pair_record(p, d) for p, d in zip(pairs, per, strict=True)]
    figs += floor_figures(records)
    if lo is not None:
        figs += loaded_figures(lo, ncpu)
    return figs, per, records


def median_pair(per: list[dict[str, Figure]], key: str) -> int:
    """The index of the pair at the (lower) median of one of its figures; the first if none has it."""
    i = median_index([d[key].value for d in per])
    return 0 if i is None else i


def print_results(con: Console, title: str, figs: list[Figure], nodes: dict[str, dict],
                  runs: dict[str, StackRun | ProbeRun | None], records: list[dict] | None = None,
                  nodes_of: str = "the realtime run phase") -> None:
    wake = worst_joint_wake(nodes)
    extra_rows = [("realtime: joint controllers' wake lateness, worst of 6 (not their recorded lateness: 0)",
                   f"p50 {us_text(wake['p50'])} / p99 {us_text(wake['p99'])} us")]
    con.print(figures_table(figs, title, extra_rows))
    if records:
        con.print(pairs_table(records))
    for name, r in runs.items():
        if isinstance(r, ProbeRun):
            con.print(f"{name}: {probe_text(r)}")
        elif r is not None:
            con.print(f"{name} run: {exit_text(r)}")
    con.print(node_table(nodes, f"where the time goes: each process in {nodes_of} (us)"))


def check_pairs(pairs: int) -> int:
    if pairs < 1:
        raise ValueError(f"--pairs {pairs}: must be at least 1")
    return pairs


def main(json_path: str | Path | None = None, load: bool = False, console: Console | None = None,
         rerun: bool = False, pairs: int = DEFAULT_PAIRS) -> int:
    check_pairs(pairs)
    con = console or (Console() if sys.stdout.isatty() else Console(width=100))
    t_begin = time.monotonic()
    from hil.bus.netns import enter_private_netns
    from hil.sim.build import load_run

    isolated = enter_private_netns()  # before any thread starts; every child inherits it
    root = Path(tempfile.mkdtemp(prefix="hil-bench-loop-"))
    cfg = bench_config()
    config = write_bench_config(root)
    cycles = load_run(cfg)[2].n_steps  # the probe runs as many as the stack
    machine = machine_info()
    ncpu = machine["nproc"]
    exe, cyc_where = find_cyclictest()
    policy = cyclictest_policy(cfg)
    machine["cyclictest"] = exe
    net = "private network namespace" if isolated else "ordinary namespace, 127.0.0.1 TTL 0"
    con.print(machine_text(machine))
    con.print(f"runs in {root} ({net}; ports ctrl {BENCH_PORTS['ctrl']}, wiring {BENCH_PORTS['wiring']}; "
              f"config {config}); {cfg.run.scheme} on {cfg.run.trajectory}, period {cfg.run.period_s * 1e3:g} ms; "
              f"{pairs} pair{'s' if pairs > 1 else ''} of the probe and the stack, {cycles} cycles each")

    done: list[Pair] = []
    for k in range(1, pairs + 1):
        pair = Pair(k)
        sfx, of = pair.suffix, f"pair {k} of {pairs}: "
        con.print(f"{of}probe, realtime ...")
        pair.probe_rt = run_probe(root / f"probe-realtime{sfx}.json", "realtime", cycles)
        con.print(f"{of}realtime run, cyclictest beside it ...")
        cyc_run = Cyclictest(exe, cfg.run.period_s, policy.get("priority"), root / f"cyclictest{sfx}.txt",
                             policy.get("cpu")) if exe else None
        try:
            pair.rt = run_hil(config, root / f"realtime{sfx}", "realtime", beside=cyc_run)
        finally:
            pair.cyc, pair.cyc_note = cyc_run.stop() if cyc_run else (None, cyc_where)
        con.print(f"{of}probe, lockstep ...")
        pair.probe_ls = run_probe(root / f"probe-lockstep{sfx}.json", "lockstep", cycles)
        con.print(f"{of}lockstep run ...")
        pair.ls = run_hil(config, root / f"lockstep{sfx}", "lockstep")
        done.append(pair)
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

    figs, per, records = evaluate_pairs(done, lo, policy, ncpu)
    i_rt, i_ls = median_pair(per, "stack_cpu_fraction"), median_pair(per, "lockstep_rtf")
    rt, ls = done[i_rt].rt, done[i_ls].ls  # the median runs: the node table, and what Rerun on is held against
    if rerun:
        figs += rerun_figures(rt, ls, rt_on, ls_on, ncpu)
    nodes = node_figures(rt)
    stack_runs: dict[str, StackRun | None] = {}
    shown: dict[str, StackRun | ProbeRun | None] = {}
    for p in done:
        stack_runs.update({f"realtime{p.suffix}": p.rt, f"lockstep{p.suffix}": p.ls})
        shown.update({f"probe realtime{p.suffix}": p.probe_rt, f"realtime{p.suffix}": p.rt,
                      f"probe lockstep{p.suffix}": p.probe_ls, f"lockstep{p.suffix}": p.ls})
    stack_runs.update({"loaded": lo, "realtime-rerun": rt_on, "lockstep-rerun": ls_on})
    shown.update({"loaded": lo, "realtime-rerun": rt_on, "lockstep-rerun": ls_on})
    nodes_of = "the realtime run phase" if pairs == 1 else f"the realtime run phase of pair {i_rt + 1} (median CPU)"
    print_results(con, f"hil bench loop: {cfg.run.scheme} on {cfg.run.trajectory}, {cfg.run.period_s * 1e3:g} ms, "
                       f"9 processes + bus tap, {pairs} pair{'s' if pairs > 1 else ''}", figs, nodes, shown,
                  records, nodes_of)
    if lo is not None:
        con.print(f"loaded run: CPU hog pids {hog_pids} ({ncpu} busy loops at nice 0, killed after the run)")
    machine["loadavg_after"] = loadavg()
    ran = {name: r for name, r in stack_runs.items() if r is not None and name not in ("realtime-rerun",
                                                                                        "lockstep-rerun")}
    machine["cpu_busy_during"] = {name: r.busy for name, r in ran.items()}
    extra = {"runs": {name: str(r.out) for name, r in ran.items()},
             "config": str(config), "isolated": isolated, "scheme": cfg.run.scheme,
             "trajectory": cfg.run.trajectory, "period_s": cfg.run.period_s,
             "cyclictest_policy": policy if exe else None,
             "pairs": pairs, "probe_pairs": records, "probe_cycles": cycles,
             "nodes_pair": i_rt + 1}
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
