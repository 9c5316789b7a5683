"""The bench's figures: each beside its target, judged, printed in one table, written as JSON.

`TARGETS` holds the realtime and lockstep runs' figures (their JSON keys, in the order printed); the
`--rerun` and `--load` figures have their own tables (`hil.bench.rerun`, `hil.bench.load`).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

from rich.table import Table

RELEASE_VS_CYCLICTEST = 3.0  # the supervisor's release lateness p99 <= this x cyclictest's p99


@dataclass(frozen=True)
class Target:
    op: str | None  # "<=", ">=", or None: a reference figure, or no target
    value: float | None
    text: str
    unit: str


# The figures, keyed as in the JSON (other tools read these keys), in the order printed.
TARGETS: dict[str, Target] = {
    "realtime_miss_rate": Target("<=", 0.01, "<= 1% (aim 0.1%)", "fraction of cycles"),
    "realtime_latency_p50_us": Target("<=", 300.0, "<= 300 us", "us"),
    "realtime_latency_p99_us": Target("<=", 800.0, "<= 800 us", "us"),
    "release_lateness_p99_us": Target("<=", None, f"<= {RELEASE_VS_CYCLICTEST:g}x cyclictest_p99_us", "us"),
    "cyclictest_p99_us": Target(None, None, "(reference)", "us"),
    "stack_cpu_fraction": Target("<=", 0.30, "<= 30% of the machine (aim 15%)", "fraction of all CPUs"),
    "lockstep_rtf": Target(">=", 3.0, ">= 3x (aim 6x)", "x real time"),
    "startup_s": Target("<=", 1.5, "<= 1.5 s", "s"),
    "lockstep_wall_s": Target("<=", 3.0, "<= 3 s", "s"),
}
NO_TARGET = Target(None, None, "none", "")


def judge(value: float | None, op: str | None, target: float | None) -> bool | None:
    """Whether `value` meets `op target`; None when there is nothing to judge."""
    if value is None or op is None or target is None:
        return None
    return bool(value <= target) if op == "<=" else bool(value >= target)


@dataclass
class Figure:
    key: str
    label: str
    value: float | None
    text: str  # the figure as printed, with its context
    target: Target
    target_value: float | None = None  # defaults to target.value
    target_text: str | None = None  # defaults to target.text
    met: bool | None = None
    why: str = ""  # printed beside the verdict
    failure: str | None = None  # the run it comes from did not complete: why (then met is False)
    extra: dict = field(default_factory=dict)  # more JSON beside the value (a median's pairs and spread)

    def to_json(self) -> dict:
        return {"value": self.value, "target": self.target_text or self.target.text,
                "target_value": self.target_value, "met": self.met, "unit": self.target.unit,
                **({"note": self.why} if self.why else {}), **self.extra}


def figure(key: str, label: str, value: float | None, text: str, *, target: Target | None = None,
           target_value: float | None = None, target_text: str | None = None, failed: str | None = None,
           met: bool | None = None, why: str = "", judged: bool = True) -> Figure:
    """A figure judged against its target. `failed`: the run it comes from did not complete, so the
    target is not met whatever the value. `judged=False`: no verdict (met stays None)."""
    t = target or TARGETS[key]
    tv = t.value if target_value is None else target_value
    if judged and met is None:
        met = judge(value, t.op, tv)
    failure = None
    if failed and t.op is not None and judged:
        met, why, failure = False, failed if not why else f"{why}; {failed}", failed
    return Figure(key, label, value, text, t, tv, target_text, met if judged else None, why, failure)


def median_index(values: list[float | None]) -> int | None:
    """The index of the (lower) median of the values that are not None: an actual pair's; None if none."""
    valued = sorted((v, i) for i, v in enumerate(values) if v is not None)
    return valued[(len(valued) - 1) // 2][1] if valued else None


def median_figure(figs: list[Figure]) -> Figure:
    """One figure from the same figure of several pairs of runs: the median pair's (for an even number,
    the lower of the two middle ones), so that its value, text, target and verdict are those of one run.
    Its text and JSON add the spread; a pair whose run failed fails it too."""
    if len(figs) == 1:
        return figs[0]
    i = median_index([f.value for f in figs])
    m = figs[0 if i is None else i]
    out = dataclasses.replace(m, extra=dict(m.extra))
    values = [f.value for f in figs]
    have = [v for v in values if v is not None]
    if have:
        lo, hi = min(have), max(have)
        some = f" ({len(have)} with a figure)" if len(have) < len(figs) else ""
        out.text = (f"{m.text}; the median of {len(figs)} pairs{some} (pair {(i or 0) + 1}); "
                    f"range {value_text(lo, m.target.unit)} to {value_text(hi, m.target.unit)}")
        out.extra.update(pairs=values, min=lo, max=hi)
    failures = [f"pair {k}: {f.failure}" for k, f in enumerate(figs, 1) if f.failure]
    if failures and out.met is not None:  # judged (a figure without a verdict keeps none)
        own = m.why[: -len(m.failure)].rstrip("; ") if m.failure and m.why.endswith(m.failure) else m.why
        out.met = False
        out.why = "; ".join([*([own] if own else []), *failures])
        out.failure = "; ".join(failures)
    return out


def pct(values: list[float] | list[int]) -> dict[str, float | None]:
    import numpy as np

    from hil.node import percentiles  # the stack's own percentiles, so that the two compare

    return percentiles(np.asarray(values, dtype=float))


def pc_text(x: float | None, digits: int = 0) -> str:
    return "-" if x is None else f"{x * 100:.{digits}f}%"


def us_text(v: float | None) -> str:
    if v is None:
        return "-"
    return f"{v:.0f}" if abs(v) >= 100 else f"{v:.1f}"


def value_text(v: float | None, unit: str) -> str:
    """A figure's value alone, as its unit prints it."""
    if v is None:
        return "-"
    if unit.startswith("fraction"):
        return pc_text(v, 2 if unit == "fraction of cycles" else 1)
    if unit == "us":
        return f"{us_text(v)} us"
    if unit.startswith("x"):
        return f"{v:.2f}x"
    if unit == "s":
        return f"{v:.2f} s"
    return f"{v:.3g}"


def sched_text(s: dict | None) -> str:
    if not s:
        return "-"
    cpu = f" cpu{s['cpu']}" if s.get("cpu") is not None else ""
    if s.get("policy") == "SCHED_FIFO":
        return f"FIFO {s.get('priority')}{cpu}"
    txt = f"OTHER nice {s.get('nice', 0)}{cpu}"
    return txt + (" (FIFO refused)" if s.get("fifo_refused") else "")


def _verdict(f: Figure) -> str:
    if f.target.op is None:
        return "-" if not f.why else f.why
    v = "n/a" if f.met is None else ("yes" if f.met else "NO")
    return v + (f" ({f.why})" if f.why else "")


FIGURES_CAPTION = (
    "torque latency: SYNC to TORQUE_CMD complete; joint wake lateness: SYNC arrival to handling (what a "
    "joint controller records as its lateness, arrival to compute, is always 0); release lateness: the "
    "supervisor's timer due to SYNC sent; cyclictest: same period and scheduling as the supervisor, its "
    "wake-ups within the realtime run phase; stack CPU: every node's, the bus tap's and the launcher's CPU "
    "time in the run phase / (run-phase wall x nproc); real-time factor: cycles x period / run-phase wall; "
    "against the probe: the stack's figure / the raw-socket probe's (hil.bench.probe) run just before it, the "
    "median over the pairs of each pair's ratio.")


def figures_table(figs: list[Figure], title: str, extra: list[tuple[str, str]] = ()) -> Table:
    t = Table(title=title, title_justify="left", caption=FIGURES_CAPTION, caption_justify="left", expand=True)
    t.add_column("measurement", overflow="fold", ratio=9)
    t.add_column("figure", overflow="fold", ratio=11)
    t.add_column("target", overflow="fold", ratio=6)
    t.add_column("met", overflow="fold", ratio=4)
    for f in figs:
        t.add_row(f.label, f.text, f.target_text or f.target.text, _verdict(f))
    for label, text in extra:
        t.add_row(label, text, "", "")
    return t


def result_json(figs: list[Figure], machine: dict, nodes: dict, extra: dict) -> dict:
    out: dict = {"machine": machine}
    for f in figs:
        out[f.key] = f.to_json()
    out["nodes"] = nodes
    out.update(extra)
    return out
