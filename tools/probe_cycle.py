"""The stack's 9-process cycle with nothing but raw sockets and `struct`: hil/bench/probe.py, run from here.

    scripts/netns .venv/bin/python tools/probe_cycle.py [--lockstep] [--tap] [--cycles N] [--json PATH]

The probe's file is run as a script, not imported from the hil package, so that its processes do not
carry numpy, numba and pydantic (see hil/bench/probe.py).
"""

from __future__ import annotations

import runpy
from pathlib import Path

PROBE = Path(__file__).resolve().parents[1] / "hil" / "bench" / "probe.py"

if __name__ == "__main__":
    runpy.run_path(str(PROBE), run_name="__main__")
