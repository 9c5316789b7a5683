"""The realtime run's figures: deadline misses, torque latency, the supervisor's release lateness against
cyclictest's, the whole stack's CPU; and per node (and the bus tap), where the time goes.
"""

from __future__ import annotations

from rich.table import Table

from hil.bench.cyclictest import MIN_WINDOW_SAMPLES, CyclicResult
from hil.bench.figures import (
    NO_TARGET,
    RELEASE_VS_CYCLICTEST,
    TARGETS,
    Figure,
    Target,
    figure,
    pc_text,
    pct,
    sched_text,
    us_text,
)
from hil.bench.runs import StackRun, stack_cpu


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
                   f"{pc_text(rate, 2)} ({d.get('misses', '-')} of {n if n is not None else '-'} cycles, deadline "
                   f"{us_text(d.get('deadline_us'))} us)" if rate is not None
                   else "no figure (see the run's exit below)",
                   target=tgt("realtime_miss_rate"), failed=failed)]
    lat = d.get("torque_latency_us") or {}
    for q in ("p50", "p99"):
        v = lat.get(q)
        figs.append(figure(f"{prefix}realtime_latency_{q}_us", f"{label_pre}torque latency {q}", v,
                           f"{us_text(v)} us" if v is not None else "-", target=tgt(f"realtime_latency_{q}_us"),
                           failed=failed))
    sup = run.node("supervisor") if run is not None else {}
    p99 = (sup.get("lateness_us") or {}).get("p99")
    rel_text = f"{us_text(p99)} us" if p99 is not None else "no figure (no supervisor record)"
    if sup.get("cycles") is not None:
        rel_text += f" ({sup['cycles']} releases, {sched_text(sup.get('sched'))})"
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
        prio = sched_text(cyc_policy) if cyc_policy and cyc_policy.get("priority") else "SCHED_OTHER"
        cyc_text = (f"{us_text(cyc_p99)} us (p50 {us_text(c['p50'])}, max {us_text(c['max'])}; "
                    f"{len(win)} wake-ups {where}, {prio})")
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
    text = f"{pc_text(frac, 1)} of {ncpu} CPUs ({cpu_s:.2f} CPU-s in {phase:.2f} s)"
    pollers = (run.summary.get("idle_poll") or {}).get("pollers") or {}
    if pollers.get("cpus"):
        # Like the kernel's idle polling (PM QoS), not the stack's work: said beside it, not in it.
        text += f"; idle pollers on CPUs {pollers['cpus']} spun {pollers.get('cpu_s') or 0.0:.2f} CPU-s apart from it"
    return figure("stack_cpu_fraction", label, frac, text, failed=run.failure)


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


def _pair(d: dict | None) -> str:
    return "-" if not d else f"{us_text(d.get('p50'))} / {us_text(d.get('p99'))}"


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
        t.add_row(label, sched_text(e.get("sched")), _pair(e.get("wake_lateness_us")),
                  _pair(e.get("exec_us")), _pair(e.get("lateness_us")), "-" if cpu is None else f"{us_text(cpu)} us",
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
