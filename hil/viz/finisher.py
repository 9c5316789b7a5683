"""A warm process for the end of a run's recording (python -m hil.viz.finisher).

Importing rerun and pyarrow takes about a second; the launcher starts this process with the run, so
that the import is done while the nodes boot, and hands it the finished run's summary on stdin (one
JSON line) when the stack is down. It answers with the recording's record (one JSON line) and exits.
EOF on stdin: nothing to do. It ignores Ctrl-C (the launcher answers it, then still needs this) and
dies with the launcher.
"""

from __future__ import annotations

import ctypes
import json
import signal
import sys
from pathlib import Path


def main() -> int:
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGTERM, 0, 0, 0)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass
    import pyarrow.compute  # noqa: F401  (what the first record batch would import)
    import rerun  # noqa: F401

    from hil.config import load_config
    from hil.viz.final import finish_stack
    from hil.viz.session import Plan

    print("ready", flush=True)
    line = sys.stdin.readline()
    if not line.strip():
        return 0
    req = json.loads(line)
    out = Path(req["out"])
    try:
        info = finish_stack(load_config(out / "config.json"), out, Plan.load(out), req["summary"])
    except Exception as exc:  # the run's record stands without its recording
        info = {"error": f"{type(exc).__name__}: {exc}"}
    print(json.dumps(info, default=float), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
