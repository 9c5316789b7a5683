"""The paper's published figures (configs/paper.toml): Table 2 and the seven claims' wording."""

from __future__ import annotations

import tomllib
from functools import cache

from hil.config import CONFIGS

PAPER_FILE = CONFIGS / "paper.toml"
TABLE2_SCHEMES = ("CT3", "RCT3", "IJC3")  # the paper's Table 2, in its column order


@cache
def paper() -> dict:
    with open(PAPER_FILE, "rb") as fh:
        return tomllib.load(fh)


def table2() -> dict[str, dict[str, list[float]]]:
    """scheme -> {"max_pos_error_rad": [j1, j2, j3], "max_vel_error_rad_s": [...]} on the real arm."""
    return paper()["table2"]


def claims() -> dict[int, str]:
    return {int(k): v for k, v in paper()["claims"].items()}


def emulation() -> dict:
    """The model-error draw of the default plant and the seeds the robustness check redraws it with."""
    return paper()["emulation"]


def draw_model_errors(seed: int, n: int = 6) -> tuple[list[float], list[float]]:
    """(mass_error, inertia_error) per link, uniform within the bounds (3 decimals, as written in the config)."""
    import numpy as np

    lo, hi = emulation()["model_error_bounds"]
    rng = np.random.default_rng(seed)
    return (rng.uniform(lo, hi, n).round(3).tolist(), rng.uniform(lo, hi, n).round(3).tolist())
