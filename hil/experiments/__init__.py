"""The paper's experiments, one command each: `hil experiment NAME [--out DIR]` (docs/paper.md).

Each module defines `run(ctx: Context) -> Outcome` (hil.experiments.common); the modules are
imported only when asked for, so `hil --help` stays fast.
"""

from __future__ import annotations

import importlib
from types import ModuleType

# name -> module; each experiment adds its line when its module lands.
EXPERIMENTS: dict[str, str] = {
    "identify": "hil.experiments.identify",
    "step": "hil.experiments.step",
    "gains": "hil.experiments.gains",
    "table2": "hil.experiments.table2",
    "complex": "hil.experiments.complex",
    "saturation": "hil.experiments.saturation",
    "claims": "hil.experiments.claims",
}


def load(name: str) -> ModuleType:
    """The experiment's module (KeyError names the experiments there are)."""
    if name not in EXPERIMENTS:
        raise KeyError(f"unknown experiment {name!r}; known: {', '.join(EXPERIMENTS)}")
    return importlib.import_module(EXPERIMENTS[name])
