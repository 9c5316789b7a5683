"""`hil experiment complex`: the all-joint trajectory under CT3, IJC2 and IJC3 (the paper's Fig. 21).

The paper gives no numbers for its complex trajectory; ours is hil.trajectory.complex_trajectory
(every joint moves at once, up to 2 rad/s and 9 rad/s^2), so the comparison is qualitative: CT3
should track best on every joint, IJC3 next, IJC2 (no acceleration feedforward) worst.
"""

from __future__ import annotations

from hil.experiments import plots
from hil.experiments.common import Context, Outcome, Run, md_table, overrides, pyplot
from hil.experiments.table2 import fmt, scheme_results

SCHEMES = ("CT3", "IJC2", "IJC3")


def figure(ctx: Context, runs: dict[str, Run]) -> object:
    """Fig. 21: the desired path and each scheme's position error, joint by joint."""
    plt = pyplot()
    n = runs["CT3"].arrays["q_d"].shape[1]
    fig, ax = plt.subplots(2, n, figsize=(2.3 * n, 4.4), sharex=True)
    t = plots.t_of(runs["CT3"])
    for j in range(n):
        ax[0, j].plot(t, runs["CT3"].arrays["q_d"][:, j], "k", linewidth=1.0)
        ax[0, j].set_title(f"joint {j + 1}", fontsize=9)
        for s in SCHEMES:
            q, _ = plots.state(runs[s])
            ax[1, j].plot(t, runs[s].arrays["q_d"][:, j] - q[:, j], **plots.style(s), label=s)
        ax[1, j].set_xlabel("t (s)")
        for a in ax[:, j]:
            a.grid(alpha=0.3)
            a.tick_params(labelsize=7)
    ax[0, 0].set_ylabel("desired (rad)")
    ax[1, 0].set_ylabel("position error (rad)")
    ax[1, 0].legend(fontsize=7)
    fig.suptitle("Fig. 21: the complex trajectory under CT3, IJC2 and IJC3", fontsize=10)
    return plots.save(fig, ctx.figure("fig21_complex"))


def run(ctx: Context) -> Outcome:
    jobs = [(s, overrides(ctx.base, {"run.scheme": s, "run.trajectory": "complex"})) for s in SCHEMES]
    runs = ctx.run_many(jobs)
    res = scheme_results(runs)
    n = len(res["CT3"]["max_pos_error_rad"])
    best = {key: [min(SCHEMES, key=lambda s, j=j, k=key: res[s][k][j]) for j in range(n)]
            for key in ("max_pos_error_rad", "max_vel_error_rad_s")}
    ct3_best = all(b == "CT3" for b in best["max_pos_error_rad"])
    ijc3_over_ijc2 = [res["IJC3"]["max_pos_error_rad"][j] < res["IJC2"]["max_pos_error_rad"][j] for j in range(n)]
    results = {"trajectory": "complex", "schemes": res, "best_per_joint": best,
               "ct3_best_on_every_joint": ct3_best, "ijc3_below_ijc2": ijc3_over_ijc2}
    fig = figure(ctx, runs)
    rows = []
    for key, what in (("max_pos_error_rad", "pos (rad)"), ("max_vel_error_rad_s", "vel (rad/s)")):
        rows += [[f"{s} {what}", *(fmt(x) for x in res[s][key])] for s in SCHEMES]
    report = ("All six joints move at once (hil.trajectory.complex_trajectory; the paper's own complex path is not "
              "published, so only its ordering is compared).\n\n"
              + md_table(["scheme", *(f"j{j + 1}" for j in range(n))], rows)
              + f"\nSmallest position error per joint: {', '.join(best['max_pos_error_rad'])}. "
              f"IJC3 below IJC2 per joint: {ijc3_over_ijc2}.\n\n![Fig. 21](fig21_complex.png)\n")
    stopped = [s for s in res if res[s]["exit_status"] != 0]
    return Outcome(results, report, [fig], ok=not stopped)
