"""The summary table a run prints (rich)."""

from __future__ import annotations

from rich.console import Console
from rich.table import Table

# Table 2 of the paper (real arm, T1): joint -> (pos, vel) per scheme.
PAPER_TABLE2 = {
    "CT3": [(0.022, 0.07), (0.023, 0.16), (0.008, 0.005)],
    "RCT3": [(0.034, 0.13), (0.04, 0.26), (0.015, 0.019)],
    "IJC3": [(0.036, 0.18), (0.032, 0.165), (0.018, 0.09)],
}


def _f(x: float | None, fmt: str = "{:.1f}") -> str:
    return "-" if x is None else fmt.format(x)


def print_summary(s: dict, title: str = "hil", console: Console | None = None) -> None:
    con = console or Console()
    t = Table(title=title)
    t.add_column("joint", justify="right")
    t.add_column("max |e_q| (rad)", justify="right")
    t.add_column("max |e_qd| (rad/s)", justify="right")
    paper = PAPER_TABLE2.get(s["scheme"]) if s["trajectory"] == "T1" else None
    if paper:
        t.add_column("paper e_q", justify="right")
        t.add_column("paper e_qd", justify="right")
    for j, (ep, ev) in enumerate(zip(s["max_pos_error_rad"], s["max_vel_error_rad_s"], strict=True)):
        row = [str(j + 1), f"{ep:.5f}", f"{ev:.4f}"]
        if paper:
            row += [f"{paper[j][0]:.3f}", f"{paper[j][1]:.3f}"] if j < 3 else ["", ""]
        t.add_row(*row)
    con.print(t)
    d = s["deadline"]
    lat = d["torque_latency_us"]
    con.print(
        f"dynamics deadline {d['deadline_us']:.0f} us: {d['misses']} missed of "
        f"{d.get('cycles_run', d['cycles'])} cycles "
        f"({100 * d['miss_rate']:.2f} %); torque latency p50 {_f(lat['p50'])} p99 {_f(lat['p99'])} "
        f"p99.9 {_f(lat['p99.9'])} max {_f(lat['max'])} us"
        if d["applies"] else "dynamics deadline: not used (IJC runs in the joint controllers)"
    )
    nodes = s.get("nodes") or []
    if nodes and any(n.get("lateness_us", {}).get("p50") is not None for n in nodes):
        # Two narrow tables rather than one wide one: at 80 columns rich would cut a wide table's
        # cells to "superv…" and "latene…". Each fits 80 columns even with 5-digit times.
        nt = Table(title="nodes: times (us)")
        nt.add_column("node", no_wrap=True, min_width=max(len(n["name"]) for n in nodes))
        for c in ("lateness p50/p99/max", "wake p50/p99", "exec p50/p99"):
            nt.add_column(c, justify="right", overflow="fold")
        ft = Table(title="nodes: cycles and frames")
        ft.add_column("node", no_wrap=True, min_width=max(len(n["name"]) for n in nodes))
        for c in ("pid", "cycles", "misses", "late", "lost"):
            ft.add_column(c, justify="right", overflow="fold")
        for n in nodes:
            la, ex, wk = n.get("lateness_us", {}), n.get("exec_us", {}), n.get("wake_lateness_us") or {}
            nt.add_row(
                n["name"],
                "/".join(_f(la.get(k), "{:.0f}") for k in ("p50", "p99", "max")),
                "/".join(_f(wk.get(k), "{:.0f}") for k in ("p50", "p99")),
                "/".join(_f(ex.get(k), "{:.1f}" if (ex.get(k) or 0) < 100 else "{:.0f}") for k in ("p50", "p99")),
            )
            ft.add_row(
                n["name"], str(n.get("pid", "-")), str(n.get("cycles", "-")),
                str(n.get("misses", 0)), str(n.get("late_frames", 0)), str(n.get("lost_frames", 0)),
            )
        con.print(nt)
        con.print(ft)
    period = s.get("period_s", 0.002)
    for bus, ld in (s.get("bus") or {}).items():
        rate = f"{ld['bitrate'] / 1e6:g} Mbit/s" + (f" / FD {ld['data_bitrate'] / 1e6:g} Mbit/s"
                                                    if ld.get("data_bitrate") else "")
        con.print(f"bus {bus} ({rate}): load mean {100 * ld['mean']:.1f} %, p99 {100 * ld['p99']:.1f} %, "
                  f"max {100 * ld['max']:.1f} % of the {1e3 * period:g} ms cycle")
    print_faults(s, con)


# Events a reader wants to see after a run; the per-node state changes are in summary.json.
_SHOWN_EVENTS = ("run", "emcy", "fault", "limit", "node", "restart")


def print_faults(s: dict, console: Console | None = None, max_events: int = 12) -> None:
    """What was injected, what detected it and what the run did: the summary's `faults`, `events`."""
    con = console or Console()
    faults = s.get("faults") or []
    if faults:
        t = Table(title="faults")
        t.add_column("#", justify="right")
        t.add_column("kind", no_wrap=True)
        t.add_column("cycles", justify="right")
        t.add_column("detected (latency)", justify="right")
        t.add_column("reaction", overflow="fold")
        for f in faults:
            det = f.get("detected_cycle")
            det_s = "no" if det is None else f"{det} ({f.get('detection_latency_cycles')})"
            stop = f.get("stopped_at_cycle")
            reaction = f.get("reaction") or ("" if stop is None else f"stopped at cycle {stop}")
            if not f.get("injected", True):
                reaction = f"not injected: {f.get('acts_on')}"
            t.add_row(str(f["index"]), f["kind"], f"{f['first_cycle']}-{f['last_cycle']}", det_s, reaction or "-")
        con.print(t)
    # The launcher's events (injections on the wall clock, deaths, restarts) carry no cycle.
    events = [e for e in s.get("events") or [] if e.get("kind") in _SHOWN_EVENTS and (e.get("cycle") or 0) >= 0]
    # Without faults, only a run a safety reaction stopped lists its events (a realtime run's start-up
    # deadline misses alone are no news).
    if faults or any(e.get("kind") in ("fault", "limit") for e in events):
        for e in events[:max_events]:
            # A launcher's event before it saw START (a loaded machine: the tap reads START late) has no
            # wall time.
            wall = e.get("wall_s")
            when = (f"cycle {e['cycle']:>5}" if e.get("cycle") is not None
                    else f"wall {wall:>6.2f} s" if wall is not None else "wall      - s")
            con.print(f"  {when}  {e['kind']:<6} {e.get('text', '')}")
        if len(events) > max_events:
            con.print(f"  ... {len(events) - max_events} more events in summary.json")
