"""A run's traces (numpy arrays, one row per 2 ms cycle) and the summary computed from them."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from hil.node import percentiles

# The supervisor's events that stop a run: faults (following error, a safe state, a lost peer) and the
# joint-limit e-stop.
STOP_KINDS = ("fault", "limit")


def stop_events(summary: dict) -> list[dict]:
    """The events of a summary that stopped its run (an e-stop says why)."""
    return [e for e in summary.get("events") or [] if e.get("kind") in STOP_KINDS]

TRACES_FILE = "traces.npz"


def merge(parts: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    out: dict[str, np.ndarray] = {}
    for p in parts:
        out.update(p)
    n = out["q_d"].shape[1] if "q_d" in out else 0
    # Per-joint columns recorded by the joint controllers, stacked into (N, n) arrays.
    for key in ("enc", "q", "qd_est", "u", "code", "miss", "safe", "enc_check", "torque_rx", "setpoint_rx"):
        cols = [out.pop(f"{key}_j{j}") for j in range(1, n + 1) if f"{key}_j{j}" in out]
        if len(cols) == n and n:
            out[key] = np.stack(cols, axis=1)
    return out


def save(traces: dict[str, np.ndarray], path: Path) -> None:
    tmp = path.with_suffix(".tmp.npz")
    np.savez(tmp, **traces)
    tmp.replace(path)


def load(path: Path) -> dict[str, np.ndarray]:
    with np.load(path) as z:
        return {k: z[k] for k in z.files}


def tracking_errors(tr: dict[str, np.ndarray]) -> tuple[list[float], list[float]]:
    """Max |q_d - q| and |qd_d - qd| per joint over the run, q the plant's true state."""
    N = tr["q_d"].shape[0]
    q, qd = tr["q_true"][:N], tr["qd_true"][:N]
    ep = np.nanmax(np.abs(tr["q_d"] - q), axis=0)
    ev = np.nanmax(np.abs(tr["qd_d"] - qd), axis=0)
    return [float(x) for x in ep], [float(x) for x in ev]


def deadline_summary(tr: dict[str, np.ndarray], deadline_us: float, uses_dynamics: bool) -> dict:
    N = tr["q_d"].shape[0]
    miss = tr.get("miss", np.zeros((N, 1)))
    t_done = tr.get("t_done_us", np.full(N, np.nan))
    cycles_missed = int(np.any(miss > 0, axis=1).sum()) if uses_dynamics else 0
    # Cycles that ran (a stopped run has fewer than the trajectory has samples).
    ran = int(np.isfinite(tr["u"]).any(axis=1).sum()) if "u" in tr else N
    late = t_done - deadline_us
    # 20 bins up to twice the deadline, and one open bin beyond.
    hist_edges = np.append(np.linspace(0.0, 2.0 * deadline_us, 21), np.inf)
    finite = t_done[np.isfinite(t_done)]
    hist, _ = np.histogram(finite, bins=hist_edges)
    return {
        "deadline_us": deadline_us,
        "applies": uses_dynamics,
        "cycles": int(np.isfinite(t_done).sum()) if uses_dynamics else int(N),
        "misses": cycles_missed,
        "cycles_run": ran,
        "miss_rate": cycles_missed / ran if ran else 0.0,
        "joint_misses": [int(x) for x in miss.sum(axis=0)] if uses_dynamics else [0] * miss.shape[1],
        "torque_latency_us": percentiles(t_done),
        "lateness_us": percentiles(np.maximum(late, 0.0)),
        "histogram": {"edges_us": [float(x) if np.isfinite(x) else None for x in hist_edges],
                      "counts": [int(x) for x in hist]},
    }
