"""`hil bench loop --rerun`: the realtime and lockstep runs again with the Rerun recording on (`hil run
--rerun save`: the monitor process and DIR/run.rrd, no viewer), each judged against its run with Rerun off
in the same bench (`RERUN_TARGETS`, the `rerun_` keys).
"""

from __future__ import annotations

from hil.bench.figures import Figure, Target, figure, pc_text
from hil.bench.runs import StackRun, stack_cpu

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
    text = f"{pc_text(on_rate, 2)} on, {pc_text(off_rate, 2)} off" if on_rate is not None else "no figure"
    if on_rate is not None and off_rate is not None:
        text += f" ({(on_rate - off_rate) * 100:+.2f} pp)"
    figs.append(figure("rerun_realtime_miss_rate", "Rerun on: realtime deadline misses", on_rate, text,
                       target=T["rerun_realtime_miss_rate"], target_value=tv, failed=failed, judged=tv is not None,
                       target_text=None if tv is None else f"<= off + 0.5 pp ({pc_text(tv, 2)})"))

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
    text = (f"{pc_text(on_cpu, 1)} on, {pc_text(off_cpu, 1)} off" if on_cpu is not None
            else "no figure (no monitor record)")
    if on_cpu is not None and off_cpu is not None:
        text += f" ({(on_cpu - off_cpu) * 100:+.1f} points; the monitor {pc_text(mon, 1)})"
    figs.append(figure("rerun_stack_cpu_fraction", "Rerun on: the whole stack's CPU, monitor included", on_cpu,
                       text, target=T["rerun_stack_cpu_fraction"], target_value=tv, failed=failed,
                       judged=tv is not None, target_text=None if tv is None else f"<= off + 10% ({pc_text(tv, 1)})"))
    figs.append(figure("rerun_monitor_cpu_fraction", "Rerun on: the monitor's own CPU, run phase", mon,
                       pc_text(mon, 1) if mon is not None else "no figure", target=T["rerun_monitor_cpu_fraction"],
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
