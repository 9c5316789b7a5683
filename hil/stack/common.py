"""What the launcher shares with the processes it forks (the monitor, every node's shell), in a module
that imports none of them: the process title each row runs under, and the stack's own config check.

The launcher imports the monitor and the shell to run them in its children; they import these from here,
not from the launcher, so that no import goes round in a circle (tests/test_import_graph.py).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from hil.errors import ConfigError

if TYPE_CHECKING:
    from hil.config import RunConfig

PROC_TITLE = "hil-node"  # what `ps` shows for a row: f"{PROC_TITLE} {role} --out {out}" (the monitor finds pids by it)
POLLER = "idle_poller"  # the title's role word of an idle poller (not a row of the process table)
# The keys `hil run` adds to the reference's summary.json (hil.stack.launcher writes them): a campaign's
# metric under one of them is not checked against `hil simulate`'s summary.
STACK_SUMMARY_KEYS = frozenset({"complete", "missing", "bus_tap", "scheduling", "idle_poll", "wall_s", "startup_s",
                                "launcher", "rerun"})


def check_stack_config(cfg: RunConfig) -> None:
    """What the stack needs of a config beyond what `hil simulate` does (launcher and `hil node` alike)."""
    if cfg.sim.wire != "dbc":
        raise ConfigError("sim.wire", "the stack carries DBC frames; 'ideal' is for hil simulate only")
