"""pytest plugin for the mutation runs (tools/mutation/run.py loads it with `-p mutmut_harness`).

Never part of the normal suite. It changes how fast the tests run under mutmut, never what they check:

* Order. mutmut runs each mutant's tests with `-x`, in an arbitrary order. The plugin runs the test
  files in the order of $MUTATION_FILE_ORDER (cheapest first), keeping pytest's order inside a file
  (so module fixtures are set up once), so a killed mutant is usually killed in a second.
* The oracle (tests/oracle/loop.py) is memoized, in memory and on disk ($MUTATION_ORACLE_CACHE). It
  imports nothing of hil but reads a RunConfig for numbers, so its result for a config (and, where a
  test passes them, hil's deadline misses) cannot depend on a mutant of hil. simulate() is never cached.
* Kills. Each failing test (the first under -x) and each test started is written to
  $MUTATION_KILLS_DIR as `mutant<TAB>event<TAB>test`, so the score can tell which test file killed a
  mutant (the "before" score: run.py puts the files older than the new tests first) and which test a
  timed-out mutant was in.
* Subprocesses. test_summary_recompute runs `hil simulate` as a subprocess; mutmut's stats run, which
  maps tests to the functions they call, sees only its own process. sitecustomize.py (beside this file)
  writes the functions a subprocess called to $MUTATION_HITS_DIR, and this plugin adds them to the test
  that started the subprocess.
"""

from __future__ import annotations

import hashlib
import json
import os
import pickle
import sys
from pathlib import Path

import pytest

_ORACLE: dict[str, dict] = {}
_MODULE_HITS: dict[str, set[str]] = {}


def _order() -> list[str]:
    return [s for s in os.environ.get("MUTATION_FILE_ORDER", "").split(",") if s]


@pytest.hookimpl(trylast=True)
def pytest_collection_modifyitems(session: pytest.Session, config: pytest.Config, items: list) -> None:
    order = _order()
    if order:
        rank = {name: i for i, name in enumerate(order)}
        items.sort(key=lambda it: rank.get(Path(str(it.fspath)).name, len(rank)))  # stable: pytest's order within
    _patch_oracle()


# -- the oracle's memo -------------------------------------------------------------------------------

def _cfg_key(cfg, substeps: int) -> str:
    root = str(Path(cfg.drive_path).resolve().parents[1])
    text = cfg.model_dump_json().replace(root, "<root>")
    return hashlib.sha256(f"{text}|{substeps}".encode()).hexdigest()[:24]


def _patch_oracle() -> None:
    loop = sys.modules.get("oracle.loop")
    if loop is None or getattr(loop, "_mutation_memo", False):
        return
    cache_dir = Path(os.environ["MUTATION_ORACLE_CACHE"]) if os.environ.get("MUTATION_ORACLE_CACHE") else None
    from_config, run = loop.from_config, loop.run

    def memo_from_config(cfg, substeps: int = 16):
        lp = from_config(cfg, substeps)
        lp._mutation_key = _cfg_key(cfg, substeps)
        return lp

    def memo_run(lp, cycles=None, miss=None):
        key = getattr(lp, "_mutation_key", None)
        if key is None:  # a Loop the test built or changed itself
            return run(lp, cycles, miss)
        m = b"" if miss is None else np_bytes(miss)
        k = hashlib.sha256(f"{key}|{cycles}|".encode() + m).hexdigest()[:32]
        out = _ORACLE.get(k)
        path = cache_dir / f"{k}.pkl" if cache_dir else None
        if out is None and path is not None and path.exists():
            out = pickle.loads(path.read_bytes())
            _ORACLE[k] = out
        if out is None:
            out = run(lp, cycles, miss)
            _ORACLE[k] = out
            if path is not None:
                path.parent.mkdir(parents=True, exist_ok=True)
                tmp = path.with_suffix(f".{os.getpid()}.tmp")
                tmp.write_bytes(pickle.dumps(out))
                tmp.replace(path)
        return {name: v.copy() for name, v in out.items()}

    loop.from_config, loop.run = memo_from_config, memo_run
    loop._mutation_memo = True


def np_bytes(a) -> bytes:
    import numpy as np

    a = np.ascontiguousarray(a)
    return f"{a.dtype}{a.shape}".encode() + a.tobytes()


# -- subprocess hits in mutmut's stats run -------------------------------------------------------------

@pytest.hookimpl(tryfirst=True)
def pytest_runtest_teardown(item, nextitem) -> None:
    d = os.environ.get("MUTATION_HITS_DIR")
    if not d or os.environ.get("MUTANT_UNDER_TEST") != "stats":
        return
    # A module fixture's subprocess serves every later test of the module: credit all of them.
    sticky = _MODULE_HITS.setdefault(str(item.fspath), set())
    for f in sorted(Path(d).glob("*.json")):
        sticky.update(json.loads(f.read_text()))
        f.unlink()
    if sticky:
        from mutmut.state import state

        state()._stats.update(sticky)


# -- which test killed the mutant ------------------------------------------------------------------

def _kill_log(event: str, nodeid: str) -> None:
    d, mutant = os.environ.get("MUTATION_KILLS_DIR"), os.environ.get("MUTANT_UNDER_TEST", "")
    if not d or mutant in ("", "stats", "fail", "mutant_generation"):
        return
    os.makedirs(d, exist_ok=True)
    with open(os.path.join(d, f"{os.getpid()}.tsv"), "a") as f:
        f.write(f"{mutant}\t{event}\t{nodeid}\n")


def pytest_runtest_logstart(nodeid: str, location) -> None:
    _kill_log("start", nodeid)


def pytest_runtest_logreport(report) -> None:
    if report.failed:
        _kill_log("failed", report.nodeid)

