"""One run of a campaign (or of an experiment) as a pure function: (effective config, engine) -> its row.

`run_task` writes only its own run folder (in worker-local scratch, or where the caller asks on the same
host), and returns the row: the metrics read from the run's summary.json, the exit status and reason, any
error, the wall time, the host and the Ray node it ran on, and, where the campaign keeps the folder, the
folder itself as a gzipped tar (a cluster's workers share no disk with the driver). It shares no state
with other runs, so it can run anywhere: in a Ray worker, a process pool, or in-line.

The engines are the commands' own code: `simulate` calls `hil simulate`'s `run_reference` in this
process; `stack` runs `hil run` as a subprocess (the launcher owns its signals and its children), lockstep,
in a private network namespace of its own where this process may make one (root), else on a port pair
of its own. So a row's metrics equal a direct `hil simulate` or `hil run` of the run's config, bit for bit.
"""

from __future__ import annotations

import io
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tarfile
import tempfile
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from hil.campaign.metrics import row_metrics

# Where no private namespace can be had: each worker process its own bus port pair, from its pid (one run
# at a time per worker process, and pids are distinct on a host), above the fixed ports hil uses.
PORT_BLOCK = (20000, 15000)  # first port, number of pairs
KILL_GRACE_S = 15.0  # after the timeout's SIGINT, before SIGKILL of the run's whole process group


@dataclass(frozen=True)
class Task:
    run_id: str
    config: dict[str, Any]  # the effective config, dump_config's JSON (with base_dir)
    engine: str  # "simulate" | "stack"
    metrics: tuple[str, ...]
    timeout_s: float
    keep: str = "none"  # "none" | "failed" | "all": return the folder (as a tar) when
    out_dir: str | None = None  # write the run folder here (same host), instead of scratch
    rerun: str = "off"  # the stack's --rerun (an experiment's figures)
    cpus: float = 1.0  # what the task declares to the executor
    extra: dict[str, Any] = field(default_factory=dict)  # the caller's own columns (axis values, seed)


def failed(row: dict[str, Any]) -> bool:
    """A run that could not run as a run: an error (an exception, a timeout, a crashed worker), a bad config
    (status 2) or a stack that did not start (3). A run its own supervisor stopped (status 1: an e-stop,
    a lost node) ran: that is what a fault campaign measures."""
    return row.get("error") is not None or row.get("status") not in (0, 1)


def run_task(task: Task) -> dict[str, Any]:
    """Run `task` and return its row (never raises for the run's own failures: they are the row's error)."""
    t0 = time.monotonic()
    scratch = None
    if task.out_dir is not None:
        out = Path(task.out_dir)
    else:
        scratch = Path(tempfile.mkdtemp(prefix=f"hil-{task.run_id}-"))
        out = scratch / task.run_id
    row: dict[str, Any] = {"run_id": task.run_id, **task.extra, "engine": task.engine, "status": None,
                           "reason": None, "error": None}
    summary: dict[str, Any] | None = None
    try:
        if task.engine == "simulate":
            summary = _simulate(task, out)
        elif task.engine == "stack":
            summary = _stack(task, out)
        else:
            raise ValueError(f"engine {task.engine!r}")
        exit_ = summary.get("exit") or {}
        row["status"], row["reason"] = exit_.get("status"), exit_.get("reason")
    except _TimeoutError:
        row["error"] = f"timeout: the run took longer than {task.timeout_s:g} s"
        row["reason"] = "timeout"
    except Exception as exc:  # the run's failure is its row's, never the campaign's
        from hil.errors import EXIT_CONFIG, ConfigError

        if isinstance(exc, ConfigError):
            row["status"], row["reason"] = EXIT_CONFIG, f"bad config: {exc}"
        else:
            row["error"] = f"{type(exc).__name__}: {exc}"
            row["traceback"] = traceback.format_exc(limit=8)
    if summary is not None:
        row.update(row_metrics(summary, task.metrics))
    row["wall_s"] = time.monotonic() - t0
    row["host"] = socket.gethostname()
    row["node_id"] = _ray_node()
    row["pid"] = os.getpid()
    keep = task.keep == "all" or (task.keep == "failed" and failed(row))
    if keep and scratch is not None and out.exists():
        row["folder"] = _tar(out)
    if scratch is not None:
        shutil.rmtree(scratch, ignore_errors=True)
    return row


class _TimeoutError(Exception):
    pass


def _simulate(task: Task, out: Path) -> dict[str, Any]:
    from hil.config import dump_config, parse_config
    from hil.sim.build import load_run
    from hil.sim.reference import run_reference

    cfg = parse_config(task.config, source=f"run {task.run_id}")
    load_run(cfg)  # what needs the arm (per-joint lengths, a missing URDF): a bad config, status 2
    out.mkdir(parents=True, exist_ok=True)
    dump_config(cfg, out / "config.json")
    with _Alarm(task.timeout_s):
        tr, summary = run_reference(cfg, out)
    if task.rerun == "save":
        from hil.viz import session
        from hil.viz.final import record_simulation

        record_simulation(cfg, tr, out, session.new_plan("save", None))
    return summary


class _Alarm:
    """A wall-clock limit on the block by SIGALRM, where this is the main thread (Ray's and a process pool's
    workers run tasks there); elsewhere no limit (the executor's own timeout still applies)."""

    def __init__(self, seconds: float) -> None:
        import threading

        self.seconds = seconds
        self.armed = threading.current_thread() is threading.main_thread()

    def __enter__(self) -> None:
        if self.armed:
            self.old = signal.signal(signal.SIGALRM, self._fire)
            signal.setitimer(signal.ITIMER_REAL, self.seconds)

    def __exit__(self, *exc: object) -> None:
        if self.armed:
            signal.setitimer(signal.ITIMER_REAL, 0.0)
            signal.signal(signal.SIGALRM, self.old)

    @staticmethod
    def _fire(signum: int, frame: object) -> None:
        raise _TimeoutError()


def _stack(task: Task, out: Path) -> dict[str, Any]:
    from hil.bus.netns import private_netns_argv
    from hil.config import dump_config, parse_config
    from hil.errors import EXIT_CONFIG

    raw = json.loads(json.dumps(task.config))
    isolated = private_netns_argv([]) is not None
    if not isolated:  # no namespace of its own: a port pair of its own
        first, pairs = PORT_BLOCK
        port = first + 2 * (os.getpid() % pairs)
        raw["bus"]["ctrl"]["port"], raw["bus"]["wiring"]["port"] = port, port + 1
    cfg = parse_config(raw, source=f"run {task.run_id}")
    out.parent.mkdir(parents=True, exist_ok=True)
    path = out.parent / f"{out.name}.config.json"
    dump_config(cfg, path)
    argv = [sys.executable, "-m", "hil.cli", "run", str(path), "--out", str(out), "--mode", "lockstep",
            "--rerun", task.rerun]
    if isolated:
        argv = private_netns_argv(argv) or argv
    setpriv = shutil.which("setpriv")
    if setpriv is not None:  # the run goes with this worker, should the worker be killed (a forced cancel)
        argv = [setpriv, "--pdeathsig", "TERM", "--", *argv]
    env = {k: v for k, v in os.environ.items() if k != "HIL_NETNS"}  # the fresh namespace says so itself
    with open(out.parent / f"{out.name}.log", "w") as log:
        proc = subprocess.Popen(argv, stdout=log, stderr=subprocess.STDOUT, start_new_session=True, env=env)
        try:
            rc = proc.wait(timeout=task.timeout_s)
        except subprocess.TimeoutExpired:
            _stop(proc)
            raise _TimeoutError() from None
        except BaseException:  # the campaign was interrupted, or this worker is being cancelled
            _stop(proc)
            raise
    s = out / "summary.json"
    if s.exists():
        summary = json.loads(s.read_text())
    elif rc == EXIT_CONFIG:  # refused before it made its folder: the log's last line says why
        tail = (out.parent / f"{out.name}.log").read_text().strip().splitlines()
        from hil.errors import ConfigError

        raise ConfigError("config", tail[-1] if tail else "refused")
    else:
        raise RuntimeError(f"hil run exited {rc} and wrote no summary.json")
    summary.setdefault("exit", {})
    summary["exit"].setdefault("status", rc)
    return summary


def _stop(proc: subprocess.Popen) -> None:
    """The run's whole process group: SIGINT (the launcher writes what it has), then SIGKILL."""
    try:
        os.killpg(proc.pid, signal.SIGINT)
        proc.wait(timeout=KILL_GRACE_S)
    except (ProcessLookupError, subprocess.TimeoutExpired):
        pass
    try:
        os.killpg(proc.pid, signal.SIGKILL)
    except ProcessLookupError:
        pass
    proc.wait()


def _ray_node() -> str | None:
    ray = sys.modules.get("ray")
    if ray is None or not ray.is_initialized():
        return None
    try:
        return ray.get_runtime_context().get_node_id()
    except Exception:
        return None


def _tar(folder: Path) -> bytes:
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w:gz") as tar:
        tar.add(folder, arcname=".")
    return buf.getvalue()


def untar(data: bytes, dest: Path) -> None:
    """A kept run folder, from the task's tar, into dest (made anew)."""
    if dest.exists():
        shutil.rmtree(dest)
    dest.mkdir(parents=True)
    with tarfile.open(fileobj=io.BytesIO(data), mode="r:gz") as tar:
        tar.extractall(dest, filter="data")
