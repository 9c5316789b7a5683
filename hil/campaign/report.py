"""DIR/report.md and its figures: what a campaign found, from its table.

* every metric against every axis: the median over the seeds (and over the axes not on the plot's x), its
  spread (10th to 90th percentile) as a band, one line per value of a categorical axis (a scheme);
* for a campaign with faults: per fault kind, how often it was detected, the detection latency's
  distribution (p50, p99, max), and how often a safe state or an e-stop was reached;
* for two numeric axes: a map of the report's metric (its worst joint) with the boundary where it crosses
  the threshold, and the runs that stopped, one map per value of the other axes.
"""

from __future__ import annotations

import json
import math
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np

from hil.campaign.expand import Run
from hil.campaign.spec import CampaignSpec, ReportSection
from hil.campaign.task import failed

MAX_LINES = 8  # lines per plot (values of the categorical axes); more are left to the table


def _pyplot() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _num(v: Any) -> float | None:
    if isinstance(v, bool) or v is None:
        return None
    if isinstance(v, int | float) and math.isfinite(v):
        return float(v)
    return None


def _families(rows: list[dict[str, Any]], metrics: list[str]) -> dict[str, list[str]]:
    """Metric columns grouped by the path they came from (max_pos_error_rad -> .0 .. .5)."""
    cols = sorted({k for r in rows for k in r})
    fam: dict[str, list[str]] = {}
    for m in metrics:
        if "*" in m:
            continue  # per-fault columns: the fault section
        members = [c for c in cols if c == m or c.startswith(m + ".")]
        members = [c for c in members if any(_num(r.get(c)) is not None for r in rows)]
        if members:
            fam[m] = sorted(members, key=lambda c: [int(x) if x.isdigit() else x for x in c.split(".")])
    return fam


def _is_numeric_axis(rows: list[dict[str, Any]], axis: str) -> bool:
    vals = [r.get(axis) for r in rows]
    return bool(vals) and all(_num(v) is not None for v in vals) and len({v for v in vals}) > 1


def write_report(out: Path, spec: CampaignSpec, runs: list[Run], rows: list[dict[str, Any]],
                 metrics: list[str]) -> Path:
    plt = _pyplot()
    axes = list(spec.axes)
    ok_rows = [r for r in rows if not failed(r)]
    lines = [f"# Campaign {out.name}", "",
             f"{len(rows)} of {len(runs)} run(s) ({len({r.point for r in runs})} point(s) x {len(spec.seed_list)} "
             f"seed(s)), engine `{spec.engine}`; {len(rows) - len(ok_rows)} failed. Every row is in "
             "`results.parquet`; `hil campaign show DIR RUN_ID` gives a run's config.", ""]
    hosts = defaultdict(int)
    for r in rows:
        hosts[(r.get("host"), r.get("node_id"))] += 1
    lines += ["| host | Ray node | runs |", "|---|---|---|"]
    lines += [f"| {h} | {(n or '-')[:12]} | {c} |" for (h, n), c in sorted(hosts.items(), key=lambda x: -x[1])]
    lines.append("")
    fails = [r for r in rows if failed(r)]
    if fails:
        lines += ["## Failed runs", "", "| run | status | reason / error |", "|---|---|---|"]
        for r in fails[:20]:
            why = str(r.get("error") or r.get("reason") or "").replace("|", "\\|")[:160]
            lines.append(f"| `{r['run_id']}` | {r.get('status')} | {why} |")
        if len(fails) > 20:
            lines.append(f"| ... | | {len(fails) - 20} more in the table |")
        lines.append("")
    figs: list[str] = []
    fam = _families(ok_rows, metrics)
    numeric_axes = [a for a in axes if _is_numeric_axis(ok_rows, a)]
    categorical = [a for a in axes if a not in numeric_axes and len({json.dumps(r.get(a)) for r in ok_rows}) > 1]
    if axes and fam:
        lines += ["## Metrics against the axes", "",
                  "Median over the seeds and the other axes' values; the band is the 10th to 90th percentile.", ""]
    for axis in axes:
        for name, cols in fam.items():
            f = _metric_figure(plt, out, ok_rows, axis, name, cols, [c for c in categorical if c != axis])
            if f:
                figs.append(f)
                lines += [f"![{name} against {axis}]({f})", ""]
    faults = _fault_section(plt, out, runs, rows, [a for a in categorical if a != "faults"])
    if faults:
        lines += faults[0]
        figs += faults[1]
    if spec.report and spec.report.orderings:
        sec, f = _orderings_section(plt, out, ok_rows, axes, spec.report)
        lines += sec
        figs += f
    if len(numeric_axes) >= 2:
        rep = spec.report or ReportSection()
        m = _map_figures(plt, out, ok_rows, rows, numeric_axes[:2], [a for a in axes if a not in numeric_axes[:2]],
                         rep)
        if m:
            lines += ["## Where it breaks", "",
                      f"The worst joint's `{rep.metric}` (median over seeds) over `{numeric_axes[0]}` x "
                      f"`{numeric_axes[1]}`; the line is where it crosses {rep.threshold:g}; a cross marks a point "
                      "where a run stopped (an e-stop or a lost node).", ""]
            for f in m:
                lines += [f"![map]({f})", ""]
    path = out / "report.md"
    path.write_text("\n".join(lines) + "\n")
    return path


def _key(v: Any) -> str:
    return v if isinstance(v, str) else json.dumps(v)


def _metric_figure(plt: Any, out: Path, rows: list[dict[str, Any]], axis: str, name: str, cols: list[str],
                   split: list[str]) -> str | None:
    if not rows or len({_key(r.get(axis)) for r in rows}) < 2:
        return None
    numeric = all(_num(r.get(axis)) is not None for r in rows)
    xs_all = sorted({_key(r.get(axis)) for r in rows}, key=lambda k: float(k) if numeric else k)
    split_key = split[0] if split else None
    groups = sorted({_key(r.get(split_key)) for r in rows})[:MAX_LINES] if split_key else [None]
    n = len(cols)
    ncol = min(n, 3)
    nrow = math.ceil(n / ncol)
    fig, axs = plt.subplots(nrow, ncol, figsize=(4.2 * ncol, 3.0 * nrow), squeeze=False)
    for i, col in enumerate(cols):
        ax = axs[i // ncol][i % ncol]
        for g in groups:
            sel = [r for r in rows if split_key is None or _key(r.get(split_key)) == g]
            xs, med, lo, hi = [], [], [], []
            for j, xk in enumerate(xs_all):
                vals = [v for r in sel if _key(r.get(axis)) == xk and (v := _num(r.get(col))) is not None]
                if vals:
                    xs.append(float(xk) if numeric else j)
                    med.append(float(np.median(vals)))
                    lo.append(float(np.percentile(vals, 10)))
                    hi.append(float(np.percentile(vals, 90)))
            if xs:
                line = ax.plot(xs, med, marker="o", ms=3, label=g if g is not None else None)[0]
                ax.fill_between(xs, lo, hi, color=line.get_color(), alpha=0.2)
        ax.set_title(col, fontsize=9)
        ax.set_xlabel(axis, fontsize=8)
        if not numeric:
            ax.set_xticks(range(len(xs_all)))
            ax.set_xticklabels([x[:14] for x in xs_all], rotation=30, ha="right", fontsize=7)
        ax.grid(alpha=0.3)
        if split_key and i == 0:
            ax.legend(fontsize=7, title=split_key, title_fontsize=7)
    for k in range(n, nrow * ncol):
        axs[k // ncol][k % ncol].axis("off")
    fig.tight_layout()
    fname = f"fig_{_slug(name)}_vs_{_slug(axis)}.png"
    fig.savefig(out / fname, dpi=90)
    plt.close(fig)
    return fname


def _slug(s: str) -> str:
    return "".join(c if c.isalnum() else "_" for c in s).strip("_")[:60]


def fault_stats(runs: list[Run], rows: list[dict[str, Any]], split: list[str] | None = None
                ) -> dict[str, dict[str, Any]]:
    """Per fault kind (the first fault of each run), and per value of the `split` axes (a scheme): runs,
    detection rate, latency percentiles in cycles, how often a safe state or an e-stop came."""
    kind_of = {r.run_id: (r.config.get("faults") or [{}])[0].get("kind") for r in runs}
    per: dict[str, list[dict[str, Any]]] = defaultdict(list)
    for row in rows:
        k = kind_of.get(row["run_id"])
        if k is not None and not failed(row):
            label = " ".join([k, *(str(row.get(a)) for a in split or ())])
            per[label].append(row)
    stats = {}
    for kind, rs in sorted(per.items()):
        lat = [v for r in rs if (v := _num(r.get("faults.0.detection_latency_cycles"))) is not None]
        detected = [r for r in rs if _num(r.get("faults.0.detected_cycle")) is not None]
        safe = [r for r in rs if any(k.startswith("faults.0.safe_state_cycle") and r[k] is not None for k in r)]
        stopped = [r for r in rs if _num(r.get("faults.0.stopped_at_cycle")) is not None]
        stats[kind] = {"runs": len(rs), "detected": len(detected) / len(rs),
                       "latency_p50": float(np.percentile(lat, 50)) if lat else None,
                       "latency_p99": float(np.percentile(lat, 99)) if lat else None,
                       "latency_max": max(lat) if lat else None, "latencies": lat,
                       "safe_state": len(safe) / len(rs), "e_stop": len(stopped) / len(rs)}
    return stats


def _fault_section(plt: Any, out: Path, runs: list[Run], rows: list[dict[str, Any]],
                   split: list[str]) -> tuple[list[str], list[str]]:
    if not any(k.startswith("faults.0.") for r in rows for k in r):  # the campaign keeps no fault metric
        return [], []
    stats = fault_stats(runs, rows, split)
    if not stats:
        return [], []
    by = f" and {', '.join(f'`{a}`' for a in split)}" if split else ""
    lines = ["## Faults", "", f"Per fault kind{by}: how often it was detected, the detection latency (cycles from "
             "the fault's first cycle), how often a joint reached its safe state and the supervisor stopped the run.",
             "", "| fault | runs | detected | latency p50 | p99 | max | safe state | e-stop |",
             "|---|---|---|---|---|---|---|---|"]

    def f(x: float | None) -> str:
        return "-" if x is None else f"{x:g}"

    for kind, s in stats.items():
        lines.append(f"| {kind} | {s['runs']} | {100 * s['detected']:.0f} % | {f(s['latency_p50'])} | "
                     f"{f(s['latency_p99'])} | {f(s['latency_max'])} | {100 * s['safe_state']:.0f} % | "
                     f"{100 * s['e_stop']:.0f} % |")
    fig, ax = plt.subplots(figsize=(max(6, 0.3 * len(stats)), 3.8))
    kinds = [k for k in stats if stats[k]["latencies"]]
    if kinds:
        ax.boxplot([stats[k]["latencies"] for k in kinds], tick_labels=kinds, showfliers=True)
        ax.set_ylabel("detection latency (cycles)")
        ax.set_yscale("symlog", linthresh=1)
        ax.tick_params(axis="x", rotation=70, labelsize=6)
        ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(out / "fig_fault_latency.png", dpi=90)
    plt.close(fig)
    lines += ["", "![detection latency per fault kind](fig_fault_latency.png)", ""]
    return lines, ["fig_fault_latency.png"]


def _worst(row: dict[str, Any], metric: str) -> float | None:
    vals = [v for k, x in row.items() if (k == metric or k.startswith(metric + ".")) and (v := _num(x)) is not None]
    return max(vals) if vals else None


def _map_figures(plt: Any, out: Path, ok: list[dict[str, Any]], rows: list[dict[str, Any]], xy: list[str],
                 others: list[str], rep: ReportSection) -> list[str]:
    xa, ya = xy
    splits = sorted({tuple(_key(r.get(a)) for a in others) for r in ok})[:MAX_LINES]
    files = []
    for sp in splits:
        sel = [r for r in ok if tuple(_key(r.get(a)) for a in others) == sp]
        xs = sorted({float(r[xa]) for r in sel})
        ys = sorted({float(r[ya]) for r in sel})
        z = np.full((len(ys), len(xs)), np.nan)
        stop = np.zeros_like(z, dtype=bool)
        for i, y in enumerate(ys):
            for j, x in enumerate(xs):
                cell = [r for r in sel if float(r[xa]) == x and float(r[ya]) == y]
                vals = [v for r in cell if (v := _worst(r, rep.metric)) is not None]
                if vals:
                    z[i, j] = float(np.median(vals))
                stop[i, j] = any(r.get("status") == 1 for r in cell)
        fig, ax = plt.subplots(figsize=(5.2, 4.0))
        mesh = ax.pcolormesh(xs, ys, z, shading="nearest", cmap="viridis")
        fig.colorbar(mesh, ax=ax, label=rep.metric)
        if len(xs) > 1 and len(ys) > 1 and np.nanmin(z) < rep.threshold < np.nanmax(z):
            ax.contour(xs, ys, z, levels=[rep.threshold], colors="red", linewidths=1.5)
        if rep.stops and stop.any():
            yy, xx = np.nonzero(stop)
            ax.scatter([xs[j] for j in xx], [ys[i] for i in yy], marker="x", color="white", s=18)
        ax.set_xlabel(xa)
        ax.set_ylabel(ya)
        title = ", ".join(f"{a} = {v}" for a, v in zip(others, sp, strict=True))
        ax.set_title(title or rep.metric, fontsize=9)
        fig.tight_layout()
        name = f"fig_map_{_slug('_'.join(sp)) or 'all'}.png"
        fig.savefig(out / name, dpi=90)
        plt.close(fig)
        files.append(name)
    return files


def ordering_stats(rows: list[dict[str, Any]], axes: list[str], o: Any) -> dict[str, Any]:
    """One ordering over the campaign: the pairs of runs that differ only in the axes it names (and agree on
    every other axis and the seed), how often lower < higher, and the margins higher / lower."""
    named = set(o.lower) | set(o.higher)
    rest = [a for a in axes if a not in named]

    def match(r: dict[str, Any], sel: dict[str, Any]) -> bool:
        return all(_key(r.get(k)) == _key(v) for k, v in sel.items())

    def key(r: dict[str, Any]) -> tuple:
        return (r.get("seed"), *(_key(r.get(a)) for a in rest))

    lows = {key(r): r for r in rows if match(r, o.lower)}
    margins, holds = [], 0
    for r in rows:
        if match(r, o.higher) and key(r) in lows:
            lo, hi = _num(lows[key(r)].get(o.metric)), _num(r.get(o.metric))
            if lo is None or hi is None:
                continue
            holds += lo < hi
            margins.append(hi / lo if lo > 0 else math.inf)
    n = len(margins)
    finite = [m for m in margins if math.isfinite(m)]
    return {"pairs": n, "holds": holds / n if n else None, "margins": finite,
            "margin_p50": float(np.median(finite)) if finite else None,
            "margin_p5": float(np.percentile(finite, 5)) if finite else None,
            "margin_min": min(finite) if finite else None}


def _orderings_section(plt: Any, out: Path, rows: list[dict[str, Any]], axes: list[str],
                       rep: ReportSection) -> tuple[list[str], list[str]]:
    lines = ["## Orderings", "", "Each ordering over the pairs of runs that differ only in what it names (the "
             "other axes and the seed equal): how often it holds, and its margin (the higher run's metric over "
             "the lower's; above 1 it holds).", "",
             "| ordering | metric | pairs | holds | margin p50 | p5 | min |", "|---|---|---|---|---|---|---|"]
    stats = [(o, ordering_stats(rows, axes, o)) for o in rep.orderings]

    def f(x: float | None) -> str:
        return "-" if x is None else f"{x:.2f}"

    for o, st in stats:
        held = "-" if st["holds"] is None else f"{100 * st['holds']:.0f} %"
        lines.append(f"| {o.name} | `{o.metric}` | {st['pairs']} | {held} | {f(st['margin_p50'])} | "
                     f"{f(st['margin_p5'])} | {f(st['margin_min'])} |")
    shown = [(o, st) for o, st in stats if st["margins"]]
    if not shown:
        return [*lines, ""], []
    fig, ax = plt.subplots(figsize=(7.5, 0.32 * len(shown) + 1.2))
    ax.boxplot([st["margins"] for _, st in shown], vert=False, tick_labels=[o.name for o, _ in shown])
    ax.axvline(1.0, color="red", lw=1)
    ax.set_xscale("log")
    ax.set_xlabel("margin: higher / lower (above 1: the ordering holds)")
    ax.tick_params(axis="y", labelsize=7)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(out / "fig_orderings.png", dpi=90)
    plt.close(fig)
    return [*lines, "", "![orderings](fig_orderings.png)", ""], ["fig_orderings.png"]
