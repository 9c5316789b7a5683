"""`hil bench loop`: parsing, figures and verdicts on canned data (no stack), and one real run.

The real run checks the JSON's shape only: the speed targets belong in the benchmark's output, not in
asserts (the shared VM decides them as much as the code does).
"""

from __future__ import annotations

import inspect
import io
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import realtime_slot
from rich.console import Console

from hil.bench import cyclictest, figures, floor, load, loop, machine, realtime, runs

PERIOD = 0.002
T0, T1 = 100.0, 103.5  # the canned realtime run phase, CLOCK_MONOTONIC
FIFO80 = {"policy": "SCHED_FIFO", "priority": 80}


def _pcts(p50: float, p99: float) -> dict:
    return {"p50": p50, "p99": p99, "p99.9": p99, "max": p99}


def canned_summary(mode: str = "realtime", t0: float = T0, phase_s: float = 3.5, n: int = 1750) -> dict:
    """What `hil run` writes, reduced to the keys the bench reads."""
    fifo = mode == "realtime"

    def sched(prio: int) -> dict:
        return {"policy": "SCHED_FIFO", "priority": prio} if fifo else {"policy": "SCHED_OTHER", "nice": 0}

    def node(name: str, prio: int, cpu: float, lateness: dict, wake: dict | None, exec_us: dict) -> dict:
        return {"name": name, "cycles": n, "lateness_us": lateness, "exec_us": exec_us, "misses": 0,
                "wake_lateness_us": wake or _pcts(None, None), "cpu_run_s": cpu, "sched": sched(prio)}

    nodes = [node("supervisor", 80, 0.4, _pcts(40.0, 90.0), None, _pcts(0.0, 0.0)),
             node("dynamics", 50, 0.3, _pcts(400.0, 500.0), _pcts(150.0, 300.0), _pcts(15.0, 20.0))]
    nodes += [node(f"joint_{j}", 60 - j, 0.2, _pcts(0.0, 0.0), _pcts(100.0 + 10 * j, 200.0 + 10 * j), _pcts(8.0, 10.0))
              for j in range(1, 7)]
    nodes.append(node("plant", 40, 0.3, _pcts(0.0, 0.0), _pcts(130.0, 280.0), _pcts(70.0, 160.0)))
    return {
        "scheme": "CT3", "trajectory": "T1", "mode": mode, "cycles": n, "period_s": PERIOD, "complete": True,
        "deadline": {"deadline_us": 1000.0, "cycles": n, "cycles_run": n, "misses": 3, "miss_rate": 3 / n,
                     "torque_latency_us": _pcts(250.0, 700.0)},
        "nodes": nodes,
        "bus_tap": {"name": "bus_tap", "cpu_s": 0.6, "cpu_run_s": 0.5, "sched": sched(1)},
        "launcher": {"cpu_s": 0.1, "run_s": phase_s + 0.5},
        "events": [{"cycle": -1, "wall": t0, "kind": "run", "text": f"start: {n} cycles"},
                   {"cycle": 3, "wall": t0 + 0.1, "kind": "emcy", "text": "joint_1: deadline missed"},
                   {"cycle": n - 1, "wall": t0 + phase_s, "kind": "run", "text": "stop: done"}],
        "scheduling": {nd["name"]: nd["sched"] for nd in nodes},
        "exit": {"status": 0, "reason": "run complete"},
        "startup_s": 0.9, "wall_s": phase_s + 2.0,
    }


def canned_run(mode: str = "realtime", launch_before: float = 1.2, after: float = 0.8, **kw: object) -> runs.StackRun:
    s = canned_summary(mode, **kw)  # type: ignore[arg-type]
    run = runs.StackRun(mode, Path(f"/tmp/canned/{mode}"), rc=0, summary=s, busy=0.5)
    t0, t1 = run.run_window
    run.t_launch, run.t_exit = t0 - launch_before, t1 + after
    return run


def canned_cyclictest(t_base: float = 98.0, inside_us: int = 40, outside_us: int = 5000) -> cyclictest.CyclicResult:
    """`cyclictest -v` lines, each read 3-11 ms after its wake-up; latencies high outside the run phase."""
    lines = [(0.0 + t_base, "# /dev/cpu_dma_latency set to 0us"), (t_base, "Thread 0 Interval: 2000")]
    for c in range(3000):
        t = t_base + c * PERIOD
        lat = inside_us if T0 <= t <= T1 else outside_us
        lines.append((t + 0.003 + (c % 5) * 0.002, f"       0:    {c:5d}:    {lat:5d}"))
    lines.append((t_base + 7.0, "       1:        0:      999"))  # another thread: not ours
    lines.append((t_base + 7.0, "T: 0 ( 4242) P:80 I:2000 C:   3000 Min:     40 Act:   40 Avg:   40 Max:  5000"))
    return cyclictest.parse_cyclictest(lines, PERIOD)


def evaluate(rt: runs.StackRun | None = None, ls: runs.StackRun | None = None, lo: runs.StackRun | None = None,
             cyc: cyclictest.CyclicResult | None = None, policy: dict | None = FIFO80, note: str = "ok",
             ncpu: int = 2) -> dict[str, figures.Figure]:
    figs = loop.evaluate(rt, ls, lo, cyc, note, policy, ncpu)
    return {f.key: f for f in figs}


# --- cyclictest -------------------------------------------------------------------------------------


def test_parse_cyclictest_verbose_and_its_time_base() -> None:
    r = canned_cyclictest()
    assert r.n == 3000 and r.cycles[:3] == [0, 1, 2]
    assert r.t_base == pytest.approx(98.003, abs=1e-9)  # the earliest read, 3 ms after the wake-up
    inside = r.window(T0, T1)
    assert 1745 <= len(inside) <= 1752
    assert figures.pct(inside)["p99"] == 40.0  # the 5 ms wake-ups outside the run phase are cut out
    assert figures.pct(r.window(None, None))["p99"] == 5000.0


def test_parse_cyclictest_nothing() -> None:
    r = cyclictest.parse_cyclictest([(1.0, "cyclictest: unrecognized option '--nope'")], PERIOD)
    assert r.n == 0 and r.t_base is None and r.window(0.0, 1.0) == []


def test_bench_never_installs(monkeypatch: pytest.MonkeyPatch) -> None:
    for mod in (cyclictest, figures, floor, load, loop, machine, realtime, runs):
        assert "apt-get" not in inspect.getsource(mod), mod.__name__
    monkeypatch.setenv("PATH", "/nonexistent")
    exe, why = cyclictest.find_cyclictest()
    assert exe is None and "missing" in why


# --- targets ----------------------------------------------------------------------------------------


def test_judge() -> None:
    assert figures.judge(0.01, "<=", 0.01) is True
    assert figures.judge(0.011, "<=", 0.01) is False
    assert figures.judge(3.0, ">=", 3.0) is True
    assert figures.judge(2.9, ">=", 3.0) is False
    assert figures.judge(None, "<=", 1.0) is None
    assert figures.judge(1.0, None, None) is None
    assert figures.judge(1.0, "<=", None) is None


def test_targets_as_specified() -> None:
    t = figures.TARGETS
    assert list(t) == ["realtime_miss_rate", "realtime_latency_p50_us", "realtime_latency_p99_us",
                       "release_lateness_p99_us", "cyclictest_p99_us", "stack_cpu_fraction", "lockstep_rtf",
                       "startup_s", "lockstep_wall_s"]
    assert (t["realtime_miss_rate"].op, t["realtime_miss_rate"].value) == ("<=", 0.01)
    assert t["realtime_latency_p50_us"].value == 300.0 and t["realtime_latency_p99_us"].value == 800.0
    assert t["stack_cpu_fraction"].value == 0.30
    assert (t["lockstep_rtf"].op, t["lockstep_rtf"].value) == (">=", 3.0)
    assert t["startup_s"].value == 1.5 and t["lockstep_wall_s"].value == 3.0
    assert t["cyclictest_p99_us"].op is None
    assert figures.RELEASE_VS_CYCLICTEST == 3.0
    assert not hasattr(figures, "LOCKSTEP_RTF_TARGET")


def test_figures_from_canned_runs() -> None:
    rt = canned_run("realtime")
    ls = canned_run("lockstep", t0=200.0, phase_s=1.0, launch_before=1.0, after=0.5)
    f = evaluate(rt, ls, cyc=canned_cyclictest())
    assert f["realtime_miss_rate"].value == pytest.approx(3 / 1750) and f["realtime_miss_rate"].met is True
    assert f["realtime_latency_p50_us"].value == 250.0 and f["realtime_latency_p50_us"].met is True
    assert f["realtime_latency_p99_us"].value == 700.0 and f["realtime_latency_p99_us"].met is True
    assert f["cyclictest_p99_us"].value == 40.0 and f["cyclictest_p99_us"].met is None
    rel = f["release_lateness_p99_us"]
    assert rel.value == 90.0 and rel.target_value == 120.0 and rel.met is True  # 90 <= 3 x 40
    # 0.4 + 0.3 + 6 x 0.2 + 0.3 (nodes) + 0.5 (tap) + 0.1 (launcher) = 2.8 CPU-s in 3.5 s on 2 CPUs
    assert f["stack_cpu_fraction"].value == pytest.approx(0.4) and f["stack_cpu_fraction"].met is False
    assert f["lockstep_rtf"].value == pytest.approx(1750 * PERIOD / 1.0) and f["lockstep_rtf"].met is True
    assert f["startup_s"].value == pytest.approx(1.0) and f["startup_s"].met is True
    assert f["lockstep_wall_s"].value == pytest.approx(2.5) and f["lockstep_wall_s"].met is True
    assert not any(k.startswith("loaded_") for k in f)


def test_release_lateness_against_cyclictest() -> None:
    f = evaluate(canned_run(), cyc=canned_cyclictest(inside_us=20))
    assert f["release_lateness_p99_us"].target_value == 60.0 and f["release_lateness_p99_us"].met is False
    # without cyclictest: no verdict on either, and the row says why
    f = evaluate(canned_run(), cyc=None, note="cyclictest missing (Debian rt-tests)")
    assert f["cyclictest_p99_us"].value is None and f["cyclictest_p99_us"].met is None
    assert "missing" in f["cyclictest_p99_us"].text
    assert f["release_lateness_p99_us"].value == 90.0 and f["release_lateness_p99_us"].met is None
    # cyclictest at another scheduling than the supervisor got: not comparable
    f = evaluate(canned_run(), cyc=canned_cyclictest(), policy={"policy": "SCHED_OTHER", "nice": 0})
    assert f["release_lateness_p99_us"].met is None
    assert "differs" in f["release_lateness_p99_us"].why


def test_cyclictest_window_falls_back_to_all_when_the_phase_has_none() -> None:
    cyc = canned_cyclictest(t_base=500.0)  # nothing of it inside the run phase 100..103.5
    f = evaluate(canned_run(), cyc=cyc)
    assert f["cyclictest_p99_us"].value == 5000.0 and "launch to exit" in f["cyclictest_p99_us"].text


def test_failed_run_meets_no_target() -> None:
    rt = canned_run()
    rt.rc = 1
    rt.summary["exit"] = {"status": 1, "reason": "joint_3 died"}
    ls = canned_run("lockstep", t0=200.0, phase_s=1.0, launch_before=1.0, after=0.5)
    ls.summary["events"][-1]["text"] = "stop: joint_1 lost"
    f = evaluate(rt, ls, cyc=canned_cyclictest())
    for key in ("realtime_miss_rate", "realtime_latency_p50_us", "realtime_latency_p99_us",
                "release_lateness_p99_us", "stack_cpu_fraction", "lockstep_rtf", "lockstep_wall_s"):
        assert f[key].met is False, key
    assert "joint_3 died" in f["realtime_miss_rate"].why
    assert "joint_1 lost" in f["lockstep_rtf"].why
    assert f["startup_s"].met is True  # judged on its own: START came 1 s after the launch


def test_run_that_never_stopped() -> None:
    ls = canned_run("lockstep", t0=200.0, phase_s=1.0)
    ls.rc, ls.error = 130, "hil run did not end in 45 s; stopped"
    del ls.summary["events"][-1]
    ls.summary["nodes"][0]["cycles"] = 78
    f = evaluate(canned_run(), ls, cyc=canned_cyclictest())
    assert f["lockstep_rtf"].value is None and f["lockstep_rtf"].met is False
    assert "78 of 1750 cycles" in f["lockstep_rtf"].text and "45 s" in f["lockstep_rtf"].why
    assert f["startup_s"].value == pytest.approx(1.2) and f["startup_s"].met is True
    assert f["lockstep_wall_s"].met is False


def test_missing_cpu_figure_named() -> None:
    rt = canned_run()
    del rt.summary["bus_tap"]["cpu_run_s"]
    f = evaluate(rt, cyc=canned_cyclictest())["stack_cpu_fraction"]
    assert f.value is None and "bus_tap.cpu_run_s" in f.text


def test_idle_pollers_are_said_beside_the_stacks_cpu_not_in_it() -> None:
    rt = canned_run()
    plain = evaluate(rt, cyc=canned_cyclictest())["stack_cpu_fraction"]
    assert "idle pollers" not in plain.text and "pollers" not in runs.exit_text(rt)
    rt.summary["idle_poll"] = {"pollers": {"cpus": [0, 1], "why": None, "cpu_s": 4.25}}
    f = evaluate(rt, cyc=canned_cyclictest())["stack_cpu_fraction"]
    assert f.value == plain.value == pytest.approx(0.4)  # their spinning is not the stack's work
    assert f.text.endswith("; idle pollers on CPUs [0, 1] spun 4.25 CPU-s apart from it")
    assert "(the stack included, and the idle pollers' spinning)" in runs.exit_text(rt)


def test_loaded_figures_have_no_target() -> None:
    lo = canned_run()
    lo.summary["deadline"]["miss_rate"] = 0.5
    f = evaluate(canned_run(), lo=lo, cyc=canned_cyclictest())
    for key in load.LOADED_KEYS:
        assert f[key].met is None and f[key].target.op is None, key
    assert f["loaded_realtime_miss_rate"].value == 0.5
    assert f["loaded_realtime_miss_rate"].to_json()["unit"] == "fraction of cycles"
    assert f["loaded_release_lateness_p99_us"].to_json()["unit"] == "us"
    assert f["loaded_release_lateness_p99_us"].value == 90.0


# --- per node ---------------------------------------------------------------------------------------


def test_node_figures() -> None:
    nodes = realtime.node_figures(canned_run())
    assert list(nodes) == ["supervisor", "dynamics", *(f"joint_{j}" for j in range(1, 7)), "plant", "bus_tap"]
    j3 = nodes["joint_3"]
    assert j3["lateness_us"] == {"p50": 130.0, "p99": 230.0} == j3["wake_lateness_us"]  # wake, not the 0 recorded
    assert j3["recorded_lateness_us"] == {"p50": 0.0, "p99": 0.0} and "wake" in j3["lateness_is"]
    assert nodes["supervisor"]["lateness_us"] == {"p50": 40.0, "p99": 90.0}
    assert nodes["dynamics"]["cpu_per_cycle_us"] == pytest.approx(0.3 / 1750 * 1e6)
    assert nodes["supervisor"]["sched"] == FIFO80
    tap = nodes["bus_tap"]
    assert tap["cpu_per_cycle_us"] == pytest.approx(0.5 / 1750 * 1e6)
    assert tap["sched"] == {"policy": "SCHED_FIFO", "priority": 1}
    assert set(tap["not_recorded"]) == {"wake_lateness_us", "exec_us", "lateness_us"}
    assert realtime.worst_joint_wake(nodes) == {"p50": 160.0, "p99": 260.0}


# --- output -----------------------------------------------------------------------------------------


def _printed(width: int, load: bool = True) -> str:
    rt, ls = canned_run(), canned_run("lockstep", t0=200.0, phase_s=1.0)
    lo = canned_run() if load else None
    figs = loop.evaluate(rt, ls, lo, canned_cyclictest(), "ok", FIFO80, 2)
    con = Console(file=io.StringIO(), width=width, color_system=None)
    loop.print_results(con, "hil bench loop: CT3 on T1", figs, realtime.node_figures(rt),
                       {"realtime": rt, "lockstep": ls, "loaded": lo})
    con.print(machine.machine_text({"cpu_model": "Intel(R) Xeon(R) Processor", "nproc": 2, "kernel": "6.1",
                                 "python": "3.11.7", "loadavg_before": [7.1, 5.0, 2.2], "cpu_busy_before": 0.93,
                                 "cpu_busy_sample_s": 1.0}))
    return con.file.getvalue()  # type: ignore[attr-defined]


@pytest.mark.parametrize("width", [80, 100])
def test_tables_are_not_cut(width: int) -> None:
    out = _printed(width)
    assert "…" not in out
    assert max(len(line) for line in out.splitlines()) <= width


def test_printed_rows() -> None:
    out = _printed(250)  # wide enough for no cell to wrap
    for text in ("dynamics deadline misses", "torque latency p50", "torque latency p99",
                 "supervisor release lateness p99", "cyclictest wake-up latency p99", "stack's CPU",
                 "real-time factor", "start-up", "whole T1 run", "loaded: dynamics deadline misses",
                 "joint controllers' wake lateness", "joint_1", "bus_tap", "FIFO 80",
                 "load average 7.10 5.00 2.20", "CPU busy 93%", "Intel(R) Xeon(R) Processor", "nproc 2"):
        assert text in out, text
    assert "<= 1% (aim 0.1%)" in out and ">= 3x (aim 6x)" in out and "<= 1.5 s" in out


def test_json_entries() -> None:
    rt, ls = canned_run(), canned_run("lockstep", t0=200.0, phase_s=1.0)
    figs = loop.evaluate(rt, ls, canned_run(), canned_cyclictest(), "ok", FIFO80, 2)
    doc = json.loads(json.dumps(figures.result_json(figs, {"nproc": 2}, realtime.node_figures(rt), {})))
    for key in [*figures.TARGETS, *load.LOADED_KEYS]:
        e = doc[key]
        assert {"value", "target", "target_value", "met", "unit"} <= set(e), key
        assert isinstance(e["target"], str) and isinstance(e["value"], float), key
        assert e["met"] in (True, False, None), key
    assert doc["release_lateness_p99_us"]["target_value"] == 120.0
    assert doc["machine"] == {"nproc": 2} and "joint_1" in doc["nodes"]


def test_machine_info_parts() -> None:
    assert machine.cpu_model("processor\t: 0\nmodel name\t: Intel(R)  Xeon(R) Processor\n") == \
        "Intel(R) Xeon(R) Processor"
    m = machine.machine_info(busy_s=0.05)
    assert m["nproc"] >= 1 and m["kernel"] and m["python"]
    assert m["cpu_busy_before"] is None or 0.0 <= m["cpu_busy_before"] <= 1.0


def test_bench_config_on_its_own_ports(tmp_path: Path) -> None:
    cfg = runs.bench_config()
    assert (cfg.bus.ctrl.port, cfg.bus.wiring.port) == (47010, 47011)
    assert cfg.bus.ctrl.fd and cfg.bus.ctrl.hop_limit == 0
    assert (cfg.run.scheme, cfg.run.trajectory) == ("CT3", "T1")  # configs/default.toml
    from hil.config import load_config

    back = load_config(runs.write_bench_config(tmp_path))
    assert (back.bus.ctrl.port, back.bus.wiring.port) == (47010, 47011)


def test_cpu_hog_is_killed_on_error() -> None:
    procs: list[subprocess.Popen] = []
    with pytest.raises(RuntimeError), load.cpu_hog(2) as hogs:
        procs = hogs
        assert len(procs) == 2 and all(p.poll() is None for p in procs)
        raise RuntimeError("a run failed")
    assert all(p.returncode is not None for p in procs)
    for p in procs:
        with pytest.raises(ProcessLookupError):
            os.kill(p.pid, 0)


# --- against the probe, over pairs ----------------------------------------------------------------------


def canned_probe(mode: str = "realtime", cpu: float = 0.25, p50: float = 200.0, rtf: float = 5.0,
                 seen: int = 1750, rc: int = 0) -> floor.ProbeRun:
    """What hil.bench.probe writes, reduced to the keys the bench reads."""
    fig = {"mode": mode, "cycles": 1750, "with_tap_cpu_fraction": cpu, "nodes_cpu_fraction": cpu * 0.8,
           "torque_latency_p50_us": p50, "torque_latency_p99_us": p50 * 2, "torques_seen": seen, "rtf": rtf,
           "cpu_per_cycle_us": {"supervisor": 20.0}}
    return floor.ProbeRun(mode, Path(f"/tmp/canned/probe-{mode}.json"), 1750, rc=rc, fig=fig, wall_s=4.0)


def canned_pair(k: int, probe_cpu: float = 0.25, probe_p50: float = 200.0, probe_rtf: float = 5.0,
                p50: float = 250.0, ls_phase_s: float = 1.0) -> floor.Pair:
    rt = canned_run("realtime", t0=100.0 * k)
    rt.summary["deadline"]["torque_latency_us"]["p50"] = p50
    ls = canned_run("lockstep", t0=100.0 * k + 50.0, phase_s=ls_phase_s, launch_before=1.0, after=0.5)
    return floor.Pair(k, canned_probe("realtime", cpu=probe_cpu, p50=probe_p50), rt,
                      canned_cyclictest(t_base=100.0 * k - 2.0), "ok", canned_probe("lockstep", rtf=probe_rtf), ls)


def evaluate_pairs(pairs: list[floor.Pair], lo: runs.StackRun | None = None) -> tuple[dict[str, figures.Figure],
                                                                                      list[dict]]:
    figs, _, records = loop.evaluate_pairs(pairs, lo, FIFO80, 2)
    return {f.key: f for f in figs}, records


def test_floor_targets_as_specified() -> None:
    t = floor.FLOOR_TARGETS
    assert set(t) == {"cpu_vs_probe", "latency_p50_vs_probe", "lockstep_vs_probe", "probe_cpu_fraction",
                      "probe_latency_p50_us", "probe_lockstep_rtf"}
    assert (t["cpu_vs_probe"].op, t["cpu_vs_probe"].value) == ("<=", 1.5)
    assert (t["latency_p50_vs_probe"].op, t["latency_p50_vs_probe"].value) == ("<=", 1.5)
    assert (t["lockstep_vs_probe"].op, t["lockstep_vs_probe"].value) == (">=", 0.6)
    assert all(t[k].op is None for k in ("probe_cpu_fraction", "probe_latency_p50_us", "probe_lockstep_rtf"))
    assert floor.DEFAULT_PAIRS == 3


def test_ratios_of_one_pair() -> None:
    f, records = evaluate_pairs([canned_pair(1)])
    # stack: 2.8 CPU-s in 3.5 s on 2 CPUs = 40 %; torque p50 250 us; lockstep 1750 x 2 ms in 1.0 s = 3.5x
    assert f["cpu_vs_probe"].value == pytest.approx(0.40 / 0.25) and f["cpu_vs_probe"].met is False
    assert f["latency_p50_vs_probe"].value == pytest.approx(250.0 / 200.0) and f["latency_p50_vs_probe"].met is True
    assert f["lockstep_vs_probe"].value == pytest.approx(3.5 / 5.0) and f["lockstep_vs_probe"].met is True
    assert f["probe_cpu_fraction"].value == 0.25 and f["probe_cpu_fraction"].met is None
    assert f["probe_latency_p50_us"].value == 200.0 and f["probe_lockstep_rtf"].value == 5.0
    assert "stack 40.0%, probe 25.0%" in f["cpu_vs_probe"].text
    # one pair: the stack's figures are that pair's, as a single run's were
    one = canned_pair(1)
    alone = evaluate(one.rt, one.ls, cyc=one.cyc)
    assert f["realtime_latency_p50_us"].value == alone["realtime_latency_p50_us"].value == 250.0
    assert f["stack_cpu_fraction"].text == alone["stack_cpu_fraction"].text
    assert "pairs" not in f["stack_cpu_fraction"].to_json()
    (rec,) = records
    assert rec["pair"] == 1 and rec["failures"] == {}
    assert rec["stack_cpu_fraction"] == pytest.approx(0.4) and rec["probe_cpu_fraction"] == 0.25
    assert rec["realtime_latency_p50_us"] == 250.0 and rec["lockstep_rtf"] == pytest.approx(3.5)
    assert rec["probe_realtime"]["torques_seen"] == 1750 and rec["probe_lockstep"]["rtf"] == 5.0


def test_ratios_are_medians_of_the_pairs_ratios() -> None:
    pairs = [canned_pair(1, probe_cpu=0.25, probe_p50=200.0, p50=250.0),
             canned_pair(2, probe_cpu=0.20, probe_p50=250.0, p50=310.0, probe_rtf=4.0),
             canned_pair(3, probe_cpu=0.32, probe_p50=140.0, p50=280.0, probe_rtf=7.0)]
    f, records = evaluate_pairs(pairs)
    # cpu: 0.4 / (0.25, 0.20, 0.32) = 1.6, 2.0, 1.25: median 1.6
    assert [r["cpu_vs_probe"] for r in records] == pytest.approx([1.6, 2.0, 1.25])
    assert f["cpu_vs_probe"].value == pytest.approx(1.6) and f["cpu_vs_probe"].met is False
    assert f["cpu_vs_probe"].to_json()["min"] == pytest.approx(1.25)
    assert f["cpu_vs_probe"].to_json()["max"] == pytest.approx(2.0)
    assert "1.25x to 2.00x" in f["cpu_vs_probe"].text
    # latency: 250/200, 310/250, 280/140 = 1.25, 1.24, 2.0: the median of the ratios (1.25), not the ratio of
    # the medians (280 / 200 = 1.4)
    assert f["latency_p50_vs_probe"].value == pytest.approx(1.25) and f["latency_p50_vs_probe"].met is True
    # lockstep: 3.5 / (5, 4, 7) = 0.7, 0.875, 0.5: median 0.7
    assert f["lockstep_vs_probe"].value == pytest.approx(0.7) and f["lockstep_vs_probe"].met is True
    # the probe's own figures: the medians of its figures
    assert f["probe_cpu_fraction"].value == 0.25 and f["probe_latency_p50_us"].value == 200.0
    assert f["probe_lockstep_rtf"].value == 5.0
    assert f["probe_cpu_fraction"].to_json()["pairs"] == [0.25, 0.20, 0.32]
    # the stack's figures: the median pair's (latency p50: 250, 310, 280 -> pair 3's 280)
    lat = f["realtime_latency_p50_us"]
    assert lat.value == 280.0 and lat.met is True
    assert lat.to_json()["pairs"] == [250.0, 310.0, 280.0]
    assert (lat.to_json()["min"], lat.to_json()["max"]) == (250.0, 310.0)
    assert "the median of 3 pairs (pair 3); range 250 us to 310 us" in lat.text


def test_an_even_number_of_pairs() -> None:
    pairs = [canned_pair(1, probe_cpu=0.25, p50=250.0), canned_pair(2, probe_cpu=0.20, p50=310.0)]
    f, _ = evaluate_pairs(pairs)
    assert f["cpu_vs_probe"].value == pytest.approx((1.6 + 2.0) / 2)  # statistics.median: the middle two's mean
    assert f["realtime_latency_p50_us"].value == 250.0  # the lower middle pair's figure: an actual run's
    assert figures.median_index([3.0, None, 1.0, 2.0]) == 3 and figures.median_index([None]) is None
    assert figures.median_index([5.0, 1.0]) == 1


def test_a_failed_pair_fails_the_medians() -> None:
    bad = canned_pair(2)
    bad.rt.rc = 1
    bad.rt.summary["exit"] = {"status": 1, "reason": "joint_3 died"}
    f, records = evaluate_pairs([canned_pair(1), bad, canned_pair(3)])
    assert f["realtime_miss_rate"].met is False
    assert "pair 2: hil run exited 1: joint_3 died" in f["realtime_miss_rate"].why
    assert f["cpu_vs_probe"].met is False and "pair 2" in f["cpu_vs_probe"].why
    assert f["latency_p50_vs_probe"].met is False
    assert f["lockstep_vs_probe"].met is True  # its lockstep runs and probes all completed
    assert "cpu_vs_probe" in records[1]["failures"] and "lockstep_vs_probe" not in records[1]["failures"]


def test_a_failed_probe_fails_its_ratio() -> None:
    pair = canned_pair(1)
    pair.probe_ls = canned_probe("lockstep", seen=1200)  # frames lost: not every cycle went round
    pair.probe_rt = floor.ProbeRun("realtime", Path("/tmp/canned/p.json"), 1750, rc=1)
    f, records = evaluate_pairs([pair])
    assert f["cpu_vs_probe"].value is None and f["cpu_vs_probe"].met is False
    assert "probe realtime: the probe exited 1" in f["cpu_vs_probe"].why
    assert f["probe_cpu_fraction"].value is None and "exited 1" in f["probe_cpu_fraction"].why
    assert f["lockstep_vs_probe"].met is False and "1200 of 1750 TORQUE_CMD" in f["lockstep_vs_probe"].why
    assert f["probe_lockstep_rtf"].met is None  # a reference: no verdict, but the failure is said
    assert "1200 of 1750" in f["probe_lockstep_rtf"].why
    assert records[0]["cpu_vs_probe"] is None
    assert floor.ratio(1.0, None) is None and floor.ratio(1.0, 0.0) is None and floor.ratio(3.0, 2.0) == 1.5


def test_json_has_the_probe_keys() -> None:
    pairs = [canned_pair(1), canned_pair(2, probe_cpu=0.2), canned_pair(3, probe_cpu=0.32)]
    figs, _, records = loop.evaluate_pairs(pairs, canned_run(), FIFO80, 2)
    doc = json.loads(json.dumps(figures.result_json(figs, {"nproc": 2}, {}, {"probe_pairs": records}),
                                default=float))
    for key in floor.FLOOR_TARGETS:
        e = doc[key]
        assert {"value", "target", "target_value", "met", "unit", "pairs", "min", "max"} <= set(e), key
        assert isinstance(e["value"], float) and e["value"] > 0 and len(e["pairs"]) == 3, key
    for key in [*figures.TARGETS, *load.LOADED_KEYS]:  # the existing keys stay
        assert {"value", "target", "target_value", "met", "unit"} <= set(doc[key]), key
    assert [p["pair"] for p in doc["probe_pairs"]] == [1, 2, 3]
    for p in doc["probe_pairs"]:
        assert {"stack_cpu_fraction", "probe_cpu_fraction", "cpu_vs_probe", "realtime_latency_p50_us",
                "probe_latency_p50_us", "latency_p50_vs_probe", "lockstep_rtf", "probe_lockstep_rtf",
                "lockstep_vs_probe", "failures", "probe_realtime", "probe_lockstep", "runs"} <= set(p)
        assert set(p["runs"]) == {"probe_realtime", "realtime", "probe_lockstep", "lockstep"}


def test_probe_run_failure() -> None:
    assert canned_probe().failure is None
    assert "exited 2" in canned_probe(rc=2).failure
    assert "0 of 1750" in canned_probe(seen=0).failure
    assert canned_probe(seen=1740).failure is None  # realtime: a few cycles lost to a late torque
    assert "1740 of 1750" in canned_probe("lockstep", seen=1740).failure  # lockstep: every cycle goes round
    assert floor.ProbeRun("lockstep", Path("/x.json"), 10, error="cannot start the probe: x").failure.startswith(
        "cannot start")
    assert [floor.Pair(k).suffix for k in (1, 2, 3)] == ["", "-2", "-3"]


def _printed_pairs(width: int) -> str:
    pairs = [canned_pair(1), canned_pair(2, probe_cpu=0.2), canned_pair(3, probe_cpu=0.32)]
    figs, _, records = loop.evaluate_pairs(pairs, None, FIFO80, 2)
    con = Console(file=io.StringIO(), width=width, color_system=None)
    shown: dict = {}
    for p in pairs:
        shown.update({f"probe realtime{p.suffix}": p.probe_rt, f"realtime{p.suffix}": p.rt})
    loop.print_results(con, "hil bench loop: CT3 on T1, 3 pairs", figs, realtime.node_figures(pairs[0].rt), shown,
                       records, "the realtime run phase of pair 1 (median CPU)")
    return con.file.getvalue()  # type: ignore[attr-defined]


@pytest.mark.parametrize("width", [80, 100])
def test_pair_tables_are_not_cut(width: int) -> None:
    out = _printed_pairs(width)
    assert "…" not in out
    assert max(len(line) for line in out.splitlines()) <= width


def test_printed_pair_rows() -> None:
    out = _printed_pairs(250)
    for text in ("against the probe: the stack's CPU / the probe's", "the probe: torque latency p50",
                 "lockstep real-time factor, stack / probe", "<= 1.5x the probe's", ">= 0.6x the probe's",
                 "pair by pair", "40.0% / 25.0%", "1.60", "median", "probe realtime-2: exit 0",
                 "realtime-3 run: exit 0", "pair 1 (median CPU)"):
        assert text in out, text


def test_pairs_must_be_at_least_one(capsys: pytest.CaptureFixture[str]) -> None:
    from hil.cli import main

    for bad in ("0", "-1", "x"):
        with pytest.raises(SystemExit) as exc:
            main(["bench", "loop", "--pairs", bad])
        assert exc.value.code == 2
        assert "--pairs" in capsys.readouterr().err
    with pytest.raises(ValueError, match="--pairs 0"):
        loop.main(pairs=0)


# --- the real thing ---------------------------------------------------------------------------------


@pytest.mark.stack
def test_bench_loop_json(tmp_path: Path, private_netns: bool) -> None:
    """`hil bench loop --pairs 1 --json PATH` for real (one pair: the probe and the stack, realtime and
    lockstep; about 20-60 s here): every figure present, the probe's and the ratios positive, none asserted."""
    path = tmp_path / "bench.json"
    with realtime_slot() as fd:  # its realtime runs alone on the machine, as a user runs the bench
        done = subprocess.run([sys.executable, "-m", "hil.cli", "bench", "loop", "--pairs", "1", "--json", str(path)],
                              capture_output=True, text=True, timeout=240, check=False, pass_fds=(fd,))
    assert done.returncode == 0, done.stdout + done.stderr
    doc = json.loads(path.read_text())
    has_cyclictest = doc["machine"].get("cyclictest") is not None
    for key in figures.TARGETS:
        e = doc[key]
        assert {"value", "target", "target_value", "met", "unit"} <= set(e), key
        assert e["met"] in (True, False, None), key
        if key in ("cyclictest_p99_us",) and not has_cyclictest:
            assert e["value"] is None
            continue
        assert isinstance(e["value"], (int, float)), (key, e, done.stdout)
    if not has_cyclictest:
        assert doc["release_lateness_p99_us"]["met"] is None
    for m in ("cpu_model", "nproc", "kernel", "python", "loadavg_before", "cpu_busy_before"):
        assert m in doc["machine"], m
    assert set(doc["nodes"]) == {"supervisor", "dynamics", *(f"joint_{j}" for j in range(1, 7)), "plant", "bus_tap"}
    for run in doc["runs"].values():
        assert (Path(run) / "summary.json").exists()  # the run folders are kept
    assert set(doc["runs"]) == {"realtime", "lockstep"}
    for key in floor.FLOOR_TARGETS:  # against the probe: present and positive, whatever the verdict
        e = doc[key]
        assert {"value", "target", "target_value", "met", "unit", "pairs", "min", "max"} <= set(e), key
        assert isinstance(e["value"], (int, float)) and e["value"] > 0, (key, e, done.stdout)
    assert doc["pairs"] == 1 and len(doc["probe_pairs"]) == 1
    (pair,) = doc["probe_pairs"]
    assert pair["probe_lockstep"]["torques_seen"] == doc["probe_cycles"]  # the chained cycle went round
    assert pair["probe_realtime"]["tap_frames"] > 0 and pair["probe_lockstep"]["mode"] == "lockstep"
    for name in ("probe_realtime", "probe_lockstep"):
        assert Path(pair["runs"][name]).exists()
    assert "…" not in done.stdout
