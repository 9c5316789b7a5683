"""summary.json recomputed by the test itself from traces.npz (issue 6: tests that catch a wrong summary).

`hil simulate CONFIG --out DIR` runs through the CLI (a subprocess, as a user would) with a slow, jittery
dynamics coprocessor, so some torques miss the deadline. The test then loads DIR/traces.npz and
recomputes, in plain numpy written here (never hil.sim.trace or hil.node.percentiles), every figure of the
summary that comes from the traces: the max position and velocity error per joint, the misses, the miss
rate and per-joint misses from the `miss` flags, the torque latency and lateness percentiles from
`t_done_us`, and the histogram.

Tolerances: counts, max errors and the histogram exactly; percentiles and the miss rate to 1e-12
relative (a hand-written linear interpolation against numpy's, which rounds differently).
"""

from __future__ import annotations

import copy
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from hil.config import load_config

ROOT = Path(__file__).resolve().parents[1]
HIL = ROOT / ".venv" / "bin" / "hil"
REL = 1e-12  # percentiles and rates; everything else is compared exactly

# Modeled coprocessor at 460 +- 100 us: with the bus frames (about 540 us) the torque lands around the
# 1000 us deadline, so roughly half the cycles miss, which ones decided by the seeded jitter.
SLOW = {"timing": {"dynamics_compute_us": 460.0, "dynamics_jitter_us": 100.0, "deadline_us": 1000.0}}
RUNS = {
    "step": {"run": {"scheme": "CT3", "trajectory": "step", "seed": 7}, "trajectory": {"step_duration_s": 0.2}},
    "T1": {"run": {"scheme": "RCT3", "trajectory": "T1", "seed": 3}, "controller": {"miss_policy": "ijc"}},
}


def write_config(path: Path, sections: dict) -> Path:
    """The default config with some sections changed, as the JSON `hil simulate` reads."""
    base = load_config()
    raw = base.model_dump(mode="json")
    for sec, vals in {**SLOW, **sections}.items():
        raw.setdefault(sec, {}).update(vals)
    raw["timing"].update(SLOW["timing"])
    raw["base_dir"] = base.base_dir
    path.write_text(json.dumps(raw, indent=1) + "\n")
    return path


def hil_simulate(config: Path, out: Path) -> None:
    cmd = [str(HIL)] if HIL.exists() else [sys.executable, "-m", "hil.cli"]
    done = subprocess.run([*cmd, "simulate", str(config), "--out", str(out)], capture_output=True, text=True,
                          timeout=120, cwd=str(ROOT), check=False)
    assert done.returncode == 0, done.stdout + done.stderr


def load_run(out: Path) -> tuple[dict, dict[str, np.ndarray]]:
    summary = json.loads((out / "summary.json").read_text())
    with np.load(out / "traces.npz") as z:
        traces = {k: z[k] for k in z.files}
    return summary, traces


@pytest.fixture(scope="module", params=sorted(RUNS))
def run(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory) -> tuple[dict, dict, dict]:
    d = tmp_path_factory.mktemp(f"sim-{request.param}")
    config = write_config(d / "config.json", RUNS[request.param])
    hil_simulate(config, d / "out")
    summary, traces = load_run(d / "out")
    return summary, traces, {"config": config, "dir": d}


# -- the recomputation: plain numpy, nothing from hil ------------------------------------------------------------

def percentile(x: np.ndarray, p: float) -> float:
    """The p-th percentile by linear interpolation between order statistics (numpy's default method)."""
    s = np.sort(x)
    pos = p / 100.0 * (len(s) - 1)
    lo = math.floor(pos)
    hi = min(lo + 1, len(s) - 1)
    return float(s[lo] + (pos - lo) * (s[hi] - s[lo]))


def stats(x: np.ndarray) -> dict[str, float | None]:
    x = x[~np.isnan(x)]
    if len(x) == 0:
        return {"p50": None, "p99": None, "p99.9": None, "max": None}
    return {"p50": percentile(x, 50), "p99": percentile(x, 99), "p99.9": percentile(x, 99.9), "max": float(x.max())}


def recompute(tr: dict[str, np.ndarray], deadline_us: float) -> dict:
    """The traced part of summary.json, for a scheme that uses the coprocessor (CT, RCT)."""
    q_d, qd_d = tr["q_d"], tr["qd_d"]
    N, n = q_d.shape
    # The plant records one state more than there are cycles (the encoders of cycle N); cycle k is row k.
    q, qd = tr["q_true"][:N], tr["qd_true"][:N]
    assert np.isfinite(q).all() and np.isfinite(qd).all() and np.isfinite(q_d).all()
    pos = [float(max(abs(q_d[k, j] - q[k, j]) for k in range(N))) for j in range(n)]
    vel = [float(max(abs(qd_d[k, j] - qd[k, j]) for k in range(N))) for j in range(n)]

    miss = tr["miss"]
    assert miss.shape == (N, n) and set(np.unique(miss)) <= {0, 1}
    missed_rows = [k for k in range(N) if any(miss[k, j] != 0 for j in range(n))]
    ran = sum(1 for k in range(N) if any(np.isfinite(tr["u"][k])))
    t_done = tr["t_done_us"]
    done = t_done[~np.isnan(t_done)]
    # 20 bins of deadline/10 from 0 to twice the deadline, closed on the left, and one open bin beyond.
    width = 2.0 * deadline_us / 20
    counts = [0] * 21
    for t in done:
        b = int(t // width)
        counts[min(b, 20)] += 1
    return {
        "max_pos_error_rad": pos,
        "max_vel_error_rad_s": vel,
        "deadline": {
            "deadline_us": deadline_us,
            "applies": True,
            "cycles": len(done),
            "misses": len(missed_rows),
            "cycles_run": ran,
            "miss_rate": len(missed_rows) / ran,
            "joint_misses": [int(sum(int(miss[k, j]) for k in range(N))) for j in range(n)],
            "torque_latency_us": stats(t_done),
            "lateness_us": stats(np.where(np.isnan(t_done), np.nan, np.maximum(t_done - deadline_us, 0.0))),
            "histogram": {"edges_us": [i * width for i in range(21)] + [None], "counts": counts},
        },
    }


def mismatches(summary: dict, want: dict, path: str = "") -> list[str]:
    """Where `summary` differs from `want`: exact for ints, bools, None and max errors; REL for floats that
    come from interpolation or division."""
    out = []
    for key, w in want.items():
        p = f"{path}{key}"
        if key not in summary:
            out.append(f"{p}: missing")
            continue
        g = summary[key]
        if isinstance(w, dict):
            out += mismatches(g, w, p + ".")
        elif isinstance(w, list):
            if not isinstance(g, list) or len(g) != len(w):
                out.append(f"{p}: {g!r} != {w!r}")
            else:
                for i, (gi, wi) in enumerate(zip(g, w, strict=True)):
                    out += mismatches({str(i): gi}, {str(i): wi}, p + "[")
        elif isinstance(w, bool) or w is None or isinstance(w, int) or p.startswith("max_"):
            if type(g) is not type(w) or g != w:
                out.append(f"{p}: {g!r} != {w!r}")
        elif not (isinstance(g, float) and abs(g - w) <= REL * max(abs(w), 1.0)):
            out.append(f"{p}: {g!r} != {w!r}")
    return out


# -- the tests ---------------------------------------------------------------------------------------------------

def test_summary_equals_recomputation(run: tuple[dict, dict, dict]) -> None:
    summary, traces, _ = run
    d = summary["deadline"]
    assert 0 < d["misses"] < summary["cycles"], "the coprocessor was meant to miss some deadlines, not all"
    assert summary["cycles"] == traces["q_d"].shape[0]
    want = recompute(traces, 1000.0)
    assert sum(want["deadline"]["histogram"]["counts"]) == want["deadline"]["cycles"]
    assert mismatches(summary, want) == []
    # Each joint controller's own miss count (its node statistics) is the same as its column of flags.
    nodes = {nd["name"]: nd for nd in summary["nodes"]}
    assert [nodes[f"joint_{j}"]["misses"] for j in range(1, 7)] == want["deadline"]["joint_misses"]


def test_a_tampered_summary_is_caught(run: tuple[dict, dict, dict]) -> None:
    summary, traces, _ = run
    want = recompute(traces, 1000.0)
    j = int(np.argmax(summary["max_pos_error_rad"]))
    for edit, key in [
        (lambda s: s["max_pos_error_rad"].__setitem__(j, s["max_pos_error_rad"][j] / 2), "max_pos_error_rad["),
        (lambda s: s["max_vel_error_rad_s"].__setitem__(0, s["max_vel_error_rad_s"][0] * (1 + 1e-9)),
         "max_vel_error_rad_s["),
        (lambda s: s["deadline"].__setitem__("misses", s["deadline"]["misses"] - 1), "deadline.misses"),
        (lambda s: s["deadline"]["torque_latency_us"].__setitem__("p99", s["deadline"]["torque_latency_us"]["p99"]
                                                                  + 0.5), "deadline.torque_latency_us.p99"),
        (lambda s: s["deadline"]["histogram"]["counts"].__setitem__(10, s["deadline"]["histogram"]["counts"][10]
                                                                    + 1), "deadline.histogram.counts["),
    ]:
        bad = copy.deepcopy(summary)
        edit(bad)
        found = mismatches(bad, want)
        assert found and all(f.startswith(key) for f in found), (key, found)


@pytest.mark.parametrize("broken", ["half_max_pos_error", "one_miss_fewer"])
def test_a_wrong_summary_from_hil_itself_is_caught(broken: str, run: tuple[dict, dict, dict],
                                                    monkeypatch: pytest.MonkeyPatch) -> None:
    """hil's own summary code broken (here by monkeypatching hil.sim.trace in this process and running
    `hil simulate` through hil.cli.main): the recomputation, which never calls hil.sim.trace, disagrees."""
    from hil import cli
    from hil.sim import trace

    if broken == "half_max_pos_error":
        real = trace.tracking_errors
        monkeypatch.setattr(trace, "tracking_errors", lambda tr: ([e / 2 for e in real(tr)[0]], real(tr)[1]))
    else:
        real_d = trace.deadline_summary

        def fewer(*a: object) -> dict:
            d = real_d(*a)
            d["misses"] -= 1
            return d

        monkeypatch.setattr(trace, "deadline_summary", fewer)
    _, _, info = run
    out = info["dir"] / f"broken-{broken}"
    assert cli.main(["simulate", str(info["config"]), "--out", str(out)]) == 0
    summary, traces = load_run(out)
    found = mismatches(summary, recompute(traces, 1000.0))
    key = "max_pos_error_rad[" if broken == "half_max_pos_error" else "deadline.misses"
    assert found and all(f.startswith(key) for f in found), found
