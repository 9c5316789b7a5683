"""The figures the experiments share: small PNGs (matplotlib, Agg) drawn from a run's traces."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from hil.experiments.common import Run, pyplot

SIZE = (6.4, 3.0)
DPI = 80  # small files: they are committed under docs/paper/
COLORS = {"CT": "tab:blue", "RCT": "tab:green", "IJC": "tab:red"}
STYLES = {"1": ":", "2": "--", "3": "-"}


def style(scheme: str) -> dict:
    law, i = scheme[:-1], scheme[-1]
    return {"color": COLORS.get(law, "k"), "linestyle": STYLES.get(i, "-"), "linewidth": 1.1}


def t_of(run: Run) -> np.ndarray:
    return run.arrays["t"]


def state(run: Run) -> tuple[np.ndarray, np.ndarray]:
    """The plant's true q and qd on the cycle grid (the traces hold one row more: the state after the last)."""
    a = run.arrays
    n = a["q_d"].shape[0]
    return a["q_true"][:n], a["qd_true"][:n]


def save(fig: object, path: Path) -> Path:
    fig.tight_layout()  # type: ignore[attr-defined]
    fig.savefig(path, dpi=DPI)  # type: ignore[attr-defined]
    pyplot().close(fig)
    return path


def desired(run: Run, joint: int, path: Path, title: str) -> Path:
    """The desired position, velocity and acceleration of one joint (0-based)."""
    plt = pyplot()
    a, t = run.arrays, t_of(run)
    fig, ax = plt.subplots(1, 3, figsize=(SIZE[0] * 1.3, SIZE[1]))
    for k, (key, unit) in enumerate((("q_d", "rad"), ("qd_d", "rad/s"), ("qdd_d", "rad/s^2"))):
        ax[k].plot(t, a[key][:, joint], "k", linewidth=1.1)
        ax[k].set_xlabel("t (s)")
        ax[k].set_ylabel(f"joint {joint + 1} {key} ({unit})")
        ax[k].grid(alpha=0.3)
    fig.suptitle(title, fontsize=10)
    return save(fig, path)


def tracking(runs: dict[str, Run], scheme: str, which: str, joints: list[int], path: Path, title: str) -> Path:
    """Desired against actual (the plant's true state) for some joints of one scheme; which: q or qd."""
    plt = pyplot()
    run = runs[scheme]
    a, t = run.arrays, t_of(run)
    q, qd = state(run)
    act, des, unit = (q, a["q_d"], "rad") if which == "q" else (qd, a["qd_d"], "rad/s")
    fig, ax = plt.subplots(1, len(joints), figsize=(SIZE[0] * 1.3, SIZE[1]), squeeze=False)
    for k, j in enumerate(joints):
        ax[0, k].plot(t, des[:, j], "k--", linewidth=1.0, label="desired")
        ax[0, k].plot(t, act[:, j], **{**style(scheme), "linestyle": "-"}, label=scheme)
        ax[0, k].set_title(f"joint {j + 1}", fontsize=9)
        ax[0, k].set_xlabel("t (s)")
        ax[0, k].grid(alpha=0.3)
    ax[0, 0].set_ylabel(f"{'position' if which == 'q' else 'velocity'} ({unit})")
    ax[0, 0].legend(fontsize=8)
    fig.suptitle(title, fontsize=10)
    return save(fig, path)


def errors(runs: dict[str, Run], schemes: list[str], which: str, joint: int, path: Path, title: str) -> Path:
    """Position (q) or velocity (qd) error of one joint, desired minus actual, several schemes overlaid."""
    plt = pyplot()
    fig, ax = plt.subplots(figsize=SIZE)
    for s in schemes:
        run = runs[s]
        q, qd = state(run)
        e = run.arrays["q_d"][:, joint] - q[:, joint] if which == "q" else run.arrays["qd_d"][:, joint] - qd[:, joint]
        ax.plot(t_of(run), e, **style(s), label=s)
    ax.set_xlabel("t (s)")
    ax.set_ylabel(f"joint {joint + 1} {'position error (rad)' if which == 'q' else 'velocity error (rad/s)'}")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title(title, fontsize=10)
    return save(fig, path)


def torques(runs: dict[str, Run], schemes: list[str], joint: int, path: Path, title: str) -> Path:
    """The torque applied to one joint (the amplifier's, from the DAC code) under several schemes."""
    plt = pyplot()
    fig, ax = plt.subplots(figsize=SIZE)
    for s in schemes:
        run = runs[s]
        ax.plot(t_of(run), run.arrays["tau_cmd"][:, joint], **style(s), label=s)
    ax.set_xlabel("t (s)")
    ax.set_ylabel(f"joint {joint + 1} torque (N m)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title(title, fontsize=10)
    return save(fig, path)


def torque_split(run: Run, joint: int, path: Path, title: str) -> Path:
    """A CT run's torque on one joint split as the coprocessor computed it: D^ u, h^, g^, and their sum."""
    plt = pyplot()
    a, t = run.arrays, t_of(run)
    fig, ax = plt.subplots(figsize=SIZE)
    ax.plot(t, a["tau_ct"][:, joint], "k", linewidth=1.6, alpha=0.5, label="total")
    ax.plot(t, a["tau_inertial"][:, joint], "tab:blue", linewidth=1.0, label="inertial D^ u")
    ax.plot(t, a["tau_coriolis"][:, joint], "tab:orange", linewidth=1.0, label="centrifugal/Coriolis h^")
    ax.plot(t, a["tau_gravity"][:, joint], "tab:green", linewidth=1.0, label="gravity g^")
    ax.set_xlabel("t (s)")
    ax.set_ylabel(f"joint {joint + 1} torque (N m)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    ax.set_title(title, fontsize=10)
    return save(fig, path)
