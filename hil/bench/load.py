"""`hil bench loop --load`: one more realtime run beside a CPU hog of the bench's own (one busy loop per CPU
at nice 0, killed after the run whatever happens): how the scheduling degrades. No target (`loaded_` keys).
"""

from __future__ import annotations

import contextlib
import subprocess
import sys
from collections.abc import Iterator

from hil.bench.figures import Figure
from hil.bench.realtime import realtime_figures
from hil.bench.runs import StackRun

LOADED_KEYS = ("loaded_realtime_miss_rate", "loaded_realtime_latency_p50_us", "loaded_realtime_latency_p99_us",
               "loaded_release_lateness_p99_us")

HOG_CODE = (
    "import ctypes, os, signal\n"
    "ctypes.CDLL(None).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG: gone with the bench\n"
    "try:\n    os.nice(-os.nice(0))\nexcept OSError:\n    pass\n"
    "while True:\n    pass\n"
)


@contextlib.contextmanager
def cpu_hog(n: int) -> Iterator[list[subprocess.Popen]]:
    """`n` busy loops at nice 0 (one per CPU), killed on the way out whatever happened."""
    procs: list[subprocess.Popen] = []
    try:
        for _ in range(n):
            procs.append(subprocess.Popen([sys.executable, "-c", HOG_CODE], stdin=subprocess.DEVNULL,
                                          stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
        yield procs
    finally:
        for p in procs:
            with contextlib.suppress(ProcessLookupError):
                p.kill()
        for p in procs:
            p.wait()


def loaded_figures(lo: StackRun, ncpu: int) -> list[Figure]:
    """The loaded run's realtime figures, under the loaded_ keys, without targets."""
    return realtime_figures(lo, None, "", None, ncpu, prefix="loaded_")
