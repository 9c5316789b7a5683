"""`hil experiment table2`: T1 under all nine schemes, the paper's Table 2 and Figs. 2-20.

Every scheme runs on the same plant (configs/default.toml: one plant, nine controllers). The error is
the plant's true state against the desired one (hil.sim.trace.tracking_errors), its maximum over T1.
"""

from __future__ import annotations

from hil.config import SCHEMES
from hil.experiments import plots
from hil.experiments.common import Context, Outcome, Run, md_table, overrides
from hil.experiments.paper import TABLE2_SCHEMES, table2

JOINTS_1_3 = (0, 1, 2)


def fmt(x: float) -> str:
    """How the report prints an error (results.json has the full value)."""
    return f"{x:.4f}"


def scheme_results(runs: dict[str, Run]) -> dict[str, dict]:
    out = {}
    for s, r in runs.items():
        out[s] = {"max_pos_error_rad": r.summary["max_pos_error_rad"],
                  "max_vel_error_rad_s": r.summary["max_vel_error_rad_s"],
                  "exit_status": r.status, "faults": [e.get("text") for e in r.faults]}
    return out


def ordering(res: dict[str, dict]) -> dict[str, list[bool]]:
    """The paper's ordering on joints 1-3, per joint: CT3 below RCT3 and below IJC3 (position error)."""
    pos = {s: res[s]["max_pos_error_rad"] for s in TABLE2_SCHEMES}
    return {"CT3<RCT3": [pos["CT3"][j] < pos["RCT3"][j] for j in JOINTS_1_3],
            "CT3<IJC3": [pos["CT3"][j] < pos["IJC3"][j] for j in JOINTS_1_3]}


def paper_layout(res: dict[str, dict]) -> str:
    """Table 2's layout: joints 1-3 down, CT3, RCT3, IJC3 position and velocity across; ours (paper)."""
    ref = table2()
    header = ["joint"] + [f"{s} {w}" for s in TABLE2_SCHEMES for w in ("pos (rad)", "vel (rad/s)")]
    rows = []
    for j in JOINTS_1_3:
        row: list[object] = [j + 1]
        for s in TABLE2_SCHEMES:
            for key in ("max_pos_error_rad", "max_vel_error_rad_s"):
                row.append(f"{fmt(res[s][key][j])} ({ref[s][key][j]:g})")
        rows.append(row)
    return md_table(header, rows)


def full_tables(res: dict[str, dict]) -> str:
    n = len(next(iter(res.values()))["max_pos_error_rad"])
    out = []
    for key, what in (("max_pos_error_rad", "maximum position error (rad)"),
                      ("max_vel_error_rad_s", "maximum velocity error (rad/s)")):
        rows = [[s, *(fmt(x) for x in res[s][key])] for s in SCHEMES if s in res]
        out.append(f"All nine schemes, {what}:\n\n" + md_table(["scheme", *(f"j{j + 1}" for j in range(n))], rows))
    return "\n".join(out)


def figures(ctx: Context, runs: dict[str, Run]) -> list:
    """Figs. 2-20 of the paper, from the runs."""
    three = list(TABLE2_SCHEMES)
    figs = [plots.desired(runs["CT3"], 1, ctx.figure("fig02_desired_j2"), "Fig. 2: T1, joint 2 desired")]
    n = 3
    for s in ("CT3", "IJC3", "RCT3"):  # Figs. 3-8: tracking
        for which, word in (("q", "position"), ("qd", "velocity")):
            figs.append(plots.tracking(runs, s, which, list(JOINTS_1_3), ctx.figure(f"fig{n:02d}_{s}_{word}"),
                                       f"Fig. {n}: {s} {word} tracking, joints 1-3"))
            n += 1
    for j in JOINTS_1_3:  # Figs. 9-14: errors
        for which, word in (("q", "position"), ("qd", "velocity")):
            figs.append(plots.errors(runs, three, which, j, ctx.figure(f"fig{n:02d}_j{j + 1}_{word}_error"),
                                     f"Fig. {n}: joint {j + 1} {word} error"))
            n += 1
    for j in JOINTS_1_3:  # Figs. 15-17: applied torques
        figs.append(plots.torques(runs, three, j, ctx.figure(f"fig{n:02d}_j{j + 1}_torque"),
                                  f"Fig. {n}: joint {j + 1} applied torque"))
        n += 1
    for j in JOINTS_1_3:  # Figs. 18-20: CT3's torque split
        figs.append(plots.torque_split(runs["CT3"], j, ctx.figure(f"fig{n:02d}_CT3_j{j + 1}_split"),
                                       f"Fig. {n}: CT3 joint {j + 1} torque components"))
        n += 1
    return figs


def run(ctx: Context, schemes: tuple[str, ...] = SCHEMES) -> Outcome:
    jobs = [(s, overrides(ctx.base, {"run.scheme": s, "run.trajectory": "T1"})) for s in schemes]
    runs = ctx.run_many(jobs, figures=TABLE2_SCHEMES)
    res = scheme_results(runs)
    results: dict = {"trajectory": "T1", "schemes": res, "paper": table2()}
    figs: list = []
    report = []
    if all(s in res for s in TABLE2_SCHEMES):
        results["ordering"] = ordering(res)
        figs = figures(ctx, runs)
        report.append("Maximum tracking errors on T1, laid out like the paper's Table 2: this emulation, with the "
                      "real arm's figure in brackets.\n\n" + paper_layout(res))
        o = results["ordering"]
        report.append(f"CT3 below RCT3 on joints 1-3: {o['CT3<RCT3']}; CT3 below IJC3: {o['CT3<IJC3']}.\n")
    report.append(full_tables(res))
    stopped = [s for s in res if res[s]["exit_status"] != 0]
    if stopped:
        report.append(f"Runs that did not complete: {', '.join(stopped)} (see `results.json`, `faults`).\n")
    return Outcome(results, "\n".join(report), figs, ok=not stopped)
