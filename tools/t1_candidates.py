#!/usr/bin/env python3
"""What-if plants for T1: CT3, RCT3 and IJC3's maximum position errors on joints 1-3 (the reference).

    PYTHONPATH=. python tools/t1_candidates.py kt        amplifier torque-constant errors on joints 1-2, a 5x5 grid
    python tools/t1_candidates.py com       link 2's and link 3's centre of mass moved (+-2, +-4 cm)
    python tools/t1_candidates.py friction  joint-1 and joint-2 friction scaled
    python tools/t1_candidates.py random N [SEED]
                                            N plants: mass and inertia errors in [-10 %, +10 %],
                                            torque constants +-10 %, link 2's COM moved, kept only
                                            when the identified J stays within 10 % of D(0)

The calibration search behind docs/paper.md "CT3's joint 1". A torque-constant error and a COM
offset are not plant keys (none was adopted), so this tool sets them by patching the plant in this
process only: the amplifier delivers (1 + k) times the DAC's torque; the true arm's COM moves. Each
line: the three schemes' errors, the ordering's margin (min over joints 1-3 of the lower of RCT3 and
IJC3 over CT3; above 1 holds), the identified J against the model's D(0) (D_true(0)_jj / (1 + k_j)),
and d12(0)'s change.
"""

from __future__ import annotations

import sys

import numpy as np

import hil.plant.model as pm
from hil.arm import kernels
from hil.arm.model import ArmModel
from hil.config import PlantSection, load_config
from hil.sim import trace
from hil.sim.reference import load_run, simulate

SCHEMES = ("CT3", "RCT3", "IJC3")
KT = np.zeros(6)  # torque-constant error per joint
DCOM: dict[tuple[int, int], float] = {}  # (link, axis), 0-based, DH frame -> metres added to the COM

_true_arm = pm.true_arm
_set_dac = pm.Plant.set_dac


def _patched_true_arm(nominal: ArmModel, cfg: PlantSection) -> ArmModel:
    arm = _true_arm(nominal, cfg)
    if not DCOM:
        return arm
    com = arm.com.copy()
    for (link, axis), d in DCOM.items():
        com[link, axis] += d
    return arm.replace(com=com)


def _patched_set_dac(self: pm.Plant, j: int, code: float, cycle: int = -1) -> None:
    _set_dac(self, j, code, cycle)
    self.tau_cmd[j] *= 1.0 + KT[j]


pm.true_arm = _patched_true_arm
pm.Plant.set_dac = _patched_set_dac  # type: ignore[method-assign]

BASE = load_config()
NOMINAL = load_run(BASE)[1]


def mass_matrix(arm: ArmModel) -> np.ndarray:
    D = np.zeros((arm.n, arm.n))
    kernels.mass_matrix_py(arm.P, arm.workspace().W, np.zeros(arm.n), D)
    return D


D0 = mass_matrix(NOMINAL)


def evaluate(label: str, plant: dict | None = None, admissible_only: bool = False) -> dict[str, list[float]] | None:
    """The three schemes on T1 for this plant; with admissible_only, None (not run) when the identified J
    would fail the paper's 10 % check."""
    cfg = BASE.with_overrides(plant=plant) if plant else BASE
    Dt = mass_matrix(pm.true_arm(NOMINAL, cfg.plant))
    j_err = np.diag(Dt)[:3] / (1 + KT[:3]) / np.diag(D0)[:3] - 1
    if admissible_only and np.abs(j_err).max() > 0.10:
        return None
    out = {}
    for s in SCHEMES:
        tr = simulate(cfg.with_overrides(run={"scheme": s, "trajectory": "T1"}))
        out[s] = [float(x) for x in trace.tracking_errors(tr.arrays)[0][:3]]
    c, r, i = (out[s] for s in SCHEMES)
    margin = min(min(r[j], i[j]) / c[j] for j in range(3))
    errs = "  ".join(f"{s} " + "/".join(f"{x:.4f}" for x in out[s]) for s in SCHEMES)
    print(f"{label:34s} {errs}  margin {margin:.2f}  J-D0 {' '.join(f'{100 * x:+.1f}' for x in j_err)} %  "
          f"d12 {Dt[0, 1] / D0[0, 1] - 1:+.3f}", flush=True)
    return out


def grid_kt() -> None:
    for k1 in (-0.1, -0.05, 0.0, 0.05, 0.1):
        for k2 in (-0.1, -0.05, 0.0, 0.05, 0.1):
            KT[:2] = k1, k2
            evaluate(f"kt {k1:+.2f} {k2:+.2f}")


def grid_com() -> None:
    for link, axis in ((1, 0), (1, 1), (2, 0)):
        for d in (-0.04, -0.02, 0.02, 0.04):
            DCOM.clear()
            DCOM[(link, axis)] = d
            evaluate(f"link {link + 1} com[{axis}] {100 * d:+.0f} cm")


def grid_friction() -> None:
    c0, v0 = list(BASE.plant.coulomb_nm), list(BASE.plant.viscous_nms)
    for s1 in (0.0, 0.33, 1.0):
        for s2 in (0.5, 1.0, 1.5):
            c, v = c0.copy(), v0.copy()
            c[0], v[0], c[1], v[1] = c0[0] * s1, v0[0] * s1, c0[1] * s2, v0[1] * s2
            evaluate(f"friction j1 x{s1} j2 x{s2}", {"coulomb_nm": c, "viscous_nms": v})


def random_plants(n: int, seed: int) -> None:
    rng = np.random.default_rng(seed)
    rows = []
    for _ in range(n):
        plant = {"mass_error": rng.uniform(-0.1, 0.1, 6).round(3).tolist(),
                 "inertia_error": rng.uniform(-0.1, 0.1, 6).round(3).tolist()}
        KT[:2] = rng.uniform(-0.1, 0.1, 2)
        DCOM.clear()
        DCOM[(1, 0)], DCOM[(1, 1)] = rng.uniform(-0.02, 0.02), rng.uniform(-0.04, 0.04)
        out = evaluate(f"kt {KT[0]:+.3f} {KT[1]:+.3f} com2 {100 * DCOM[(1, 0)]:+.1f} "
                       f"{100 * DCOM[(1, 1)]:+.1f} cm", plant, admissible_only=True)
        if out is not None:
            rows.append(out)
    ct = np.array([r["CT3"] for r in rows])
    ij2 = np.array([r["IJC3"][1] for r in rows])
    margin = np.array([min(min(r["RCT3"][j], r["IJC3"][j]) / r["CT3"][j] for j in range(3)) for r in rows])
    print(f"{len(rows)} admissible plants of {n}; CT3 joint 2 / joint 1: min {np.min(ct[:, 1] / ct[:, 0]):.2f}, "
          f"median {np.median(ct[:, 1] / ct[:, 0]):.2f}; largest CT3 joint 1 with CT3 < IJC3 on joint 2: "
          f"{ct[ct[:, 1] < ij2, 0].max(initial=0):.4f}; with margin >= 1.1: {ct[margin >= 1.1, 0].max(initial=0):.4f}")


if __name__ == "__main__":
    what = sys.argv[1] if len(sys.argv) > 1 else "kt"
    if what == "random":
        random_plants(int(sys.argv[2]) if len(sys.argv) > 2 else 100, int(sys.argv[3]) if len(sys.argv) > 3 else 11)
    else:
        {"kt": grid_kt, "com": grid_com, "friction": grid_friction}[what]()
