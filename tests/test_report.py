"""The printed summary (hil/report.py) is readable on an 80-column terminal: nothing cut to "…"."""

from __future__ import annotations

import io

import pytest
from rich.console import Console

from hil.report import print_summary

NAMES = ["supervisor", "dynamics", *(f"joint_{j}" for j in range(1, 7)), "plant"]


def _pct(p50: float, p99: float, mx: float) -> dict[str, float]:
    return {"p50": p50, "p99": p99, "p99.9": mx, "max": mx}


def synthetic_summary(big: bool) -> dict:
    """A `hil run` summary as the launcher writes it (realtime, every node's statistics). `big`: the widest
    values the fields can hold (16-bit statistics, a 7-digit pid, a long run)."""
    nodes = []
    for i, name in enumerate(NAMES):
        if big:
            t, pid, cycles, frames = 65535.0, 4194304 - i, 99999, 999999
        else:
            t, pid, cycles, frames = 1136.0 + 37 * i, 7495 + i, 1751, 191 + i
        nodes.append({
            "name": name, "pid": pid, "cycles": cycles, "misses": cycles // 2, "late_frames": frames,
            "lost_frames": frames, "bad_frames": 0,
            "lateness_us": _pct(t, 9 * t if not big else t, 10 * t if not big else t),
            "wake_lateness_us": _pct(t, 8 * t if not big else t, 9 * t if not big else t),
            "exec_us": _pct(8.2 + i, 1112.0 if not big else t, 1200.0 if not big else t),
        })
    lat = _pct(2048.3, 5921.2, 6339.3)
    return {
        "scheme": "CT3", "trajectory": "T1", "mode": "realtime", "seed": 1, "cycles": 1751, "period_s": 0.002,
        "max_pos_error_rad": [0.0221, 0.0232, 0.008, 0.001, 0.002, 0.003],
        "max_vel_error_rad_s": [0.07, 0.16, 0.005, 0.01, 0.02, 0.03],
        "deadline": {"deadline_us": 1000.0, "applies": True, "cycles": 1751, "cycles_run": 1751, "misses": 1700,
                     "miss_rate": 1700 / 1751, "torque_latency_us": lat, "lateness_us": lat},
        "bus": {"ctrl": {"mean": 0.458, "p99": 0.987, "max": 1.365, "bitrate": 1_000_000,
                         "data_bitrate": 5_000_000}},
        "nodes": nodes,
    }


def render(summary: dict) -> str:
    con = Console(width=80, record=True, file=io.StringIO())
    print_summary(summary, title="hil run: CT3 on T1 (realtime)", console=con)
    return con.export_text()


@pytest.mark.parametrize("big", [False, True], ids=["typical", "widest"])
def test_summary_fits_80_columns_uncut(big: bool) -> None:
    text = render(synthetic_summary(big))
    assert "…" not in text and "..." not in text
    lines = text.splitlines()
    assert max(len(line) for line in lines) <= 80
    for header in ("lateness p50/p99/max", "wake p50/p99", "exec p50/p99", "misses", "late", "lost"):
        assert header in text, header
    for name in NAMES:
        rows = [line for line in lines if f" {name} " in line]
        assert len(rows) == 2, (name, rows)  # one row in each node table, the name whole
    if not big:
        # Typical values fit without folding: each node's figures are on its own row, whole.
        sup = [line for line in lines if " supervisor " in line]
        assert "1136/10224/11360" in sup[0] and "1136/9088" in sup[0] and "8.2/1112" in sup[0]
        assert "7495" in sup[1] and "1751" in sup[1] and "875" in sup[1] and "191" in sup[1]
    assert "of the 2 ms cycle" in " ".join(text.split())  # the line wraps at 80, it is not cut


def test_bus_load_names_the_configured_period() -> None:
    s = synthetic_summary(False)
    s["period_s"] = 0.02
    assert "of the 20 ms cycle" in " ".join(render(s).split())


def test_a_launcher_event_before_it_saw_start_prints_without_a_wall_time() -> None:
    # A lockstep crash that the launcher saw before the tap's START reached it (a loaded machine):
    # its event has wall_s None, and the summary still prints (it once raised TypeError there).
    s = synthetic_summary(False)
    s["events"] = [{"kind": "fault", "text": "joint_3 killed by its fault (exit status -9)", "wall_s": None,
                    "by": "launcher"},
                   {"kind": "fault", "text": "joint_3 restarted (pid 7)", "wall_s": 0.25, "by": "launcher"}]
    lines = render(s).splitlines()
    assert "  wall      - s  fault  joint_3 killed by its fault (exit status -9)" in lines
    assert "  wall   0.25 s  fault  joint_3 restarted (pid 7)" in lines
