"""The lockstep run's figures: the run phase's real-time factor, the start-up, the whole run's wall time."""

from __future__ import annotations

from hil.bench.figures import Figure, figure
from hil.bench.runs import StackRun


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
