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
