"""The one way hil runs many runs: tasks (`hil.campaign.task.Task`) in, rows out as they finish.

Two backends behind one interface, `Executor.run(tasks) -> rows`:

* `RayExecutor`: Ray tasks, each declaring the CPUs it needs (`Task.cpus`). With no address it starts a
  local Ray sized to this machine, on 127.0.0.1, dashboard and usage statistics off; with `auto` or
  `ray://HOST:PORT` it joins a cluster the user started (`ray start` on each host). Ray is imported here
  only, so that `hil run` and `hil simulate` start no slower.
* `LocalExecutor`: a `concurrent.futures.ProcessPoolExecutor` of `jobs` workers on this host. The same
  tasks, the same rows; `hil bench campaign` measures Ray's overhead against it.

A task's failure (an exception, a crashed worker) is its row's error; the executor never stops on one.
"""

from __future__ import annotations

import itertools
import os
import socket
import time
from collections.abc import Iterable, Iterator
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from typing import Any, Protocol

from hil.campaign.task import Task, run_task


class Executor(Protocol):
    name: str

    def capacity(self) -> int: ...

    def run(self, tasks: Iterable[Task]) -> Iterator[dict[str, Any]]: ...

    def close(self) -> None: ...


def error_row(task: Task, exc: BaseException, where: str) -> dict[str, Any]:
    return {"run_id": task.run_id, **task.extra, "engine": task.engine, "status": None, "reason": where,
            "error": f"{type(exc).__name__}: {str(exc).strip().splitlines()[-1] if str(exc).strip() else ''}",
            "wall_s": None, "host": None, "node_id": None, "pid": None}


def ray_env() -> None:
    """Telemetry off before Ray is imported: usage statistics (and Ray's own reporting of them)."""
    os.environ["RAY_USAGE_STATS_ENABLED"] = "0"
    os.environ.setdefault("RAY_DEDUP_LOGS", "0")


class RayExecutor:
    name = "ray"

    def __init__(self, address: str | None = None, num_cpus: int | None = None) -> None:
        ray_env()
        import ray

        self.ray = ray
        self.started = not ray.is_initialized()
        if self.started:
            common = {"log_to_driver": False, "configure_logging": True, "logging_level": "ERROR"}
            if address is None:
                # A new local Ray of this machine's size, every server it opens on 127.0.0.1 ("local": not a
                # cluster that `ray start` left on this machine, which ray.init() with no address would join).
                ray.init(address="local", num_cpus=num_cpus or os.cpu_count() or 1, include_dashboard=False,
                         _node_ip_address="127.0.0.1", **common)
            else:
                ip = _local_ip_towards(address)
                ray.init(address=address, **({"_node_ip_address": ip} if ip else {}), **common)
        self._remote = ray.remote(run_task)
        self._pending: dict[Any, Task] = {}

    def capacity(self) -> int:
        return max(1, int(self.ray.cluster_resources().get("CPU", 1)))

    def nodes(self) -> list[dict[str, Any]]:
        return [{"node_id": n["NodeID"], "address": n.get("NodeManagerAddress"), "cpus": n["Resources"].get("CPU")}
                for n in self.ray.nodes() if n.get("Alive")]

    def run(self, tasks: Iterable[Task]) -> Iterator[dict[str, Any]]:
        ray = self.ray
        todo = iter(tasks)
        # Twice the cluster's CPUs in flight: every worker busy, the rest queued in Ray (not all at once:
        # a campaign of 10^5 runs would hold 10^5 task specs), and Ctrl-C has little to cancel.
        window = 2 * self.capacity()
        largest = max((n["cpus"] or 0 for n in self.nodes()), default=1) or 1
        while True:
            for t in itertools.islice(todo, window - len(self._pending)):  # nothing once todo is spent
                cpus = min(t.cpus, largest)  # more than any node has would wait for ever
                ref = self._remote.options(num_cpus=cpus, max_retries=0, name=f"hil-run-{t.run_id}").remote(t)
                self._pending[ref] = t
            if not self._pending:
                return
            done, _ = ray.wait(list(self._pending), num_returns=1, timeout=1.0)
            for ref in done:
                t = self._pending.pop(ref)
                try:
                    row = ray.get(ref)
                except Exception as exc:  # the worker died (a segfault, the OOM killer), or Ray lost it
                    row = error_row(t, exc, "the task failed in Ray")
                yield row

    def close(self) -> None:
        """Stop: a Ray this started or joined is shut down, which ends this job's tasks with their workers (a
        stack run's `hil run` goes with its worker: setpriv --pdeathsig). No task is cancelled one by one
        first: a cancel that races the task's completion aborts the driver inside Ray 2.61 ("Tried to
        complete task that was not pending", seen after a Ctrl-C), and the rows are all kept either way."""
        ray = self.ray
        pending, self._pending = list(self._pending), {}
        if self.started:
            if ray.is_initialized():
                ray.shutdown()
            return
        for ref in pending:  # a Ray the caller runs: leave it up, ask its tasks to stop
            try:
                ray.cancel(ref)
            except Exception:
                pass


def _local_ip_towards(address: str) -> str | None:
    """This host's address on the route to a cluster's head (`HOST:PORT`), which the driver tells the workers
    to reach it at: Ray's own guess asks the route to a public resolver, which on a host with no default
    route (a lab's private network, a test's namespace) finds nothing. A UDP connect sends no packet."""
    if address in ("auto", "local") or address.startswith("ray://"):
        return None
    host, _, port = address.rpartition(":")
    try:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.connect((host or address, int(port) if port.isdigit() else 6379))
            return s.getsockname()[0]
    except OSError:
        return None


class LocalExecutor:
    name = "local"

    def __init__(self, jobs: int | None = None) -> None:
        import multiprocessing

        self.jobs = max(1, jobs or os.cpu_count() or 1)
        # spawn, not fork: the driver has threads (the progress bar), and a fork would copy their locks.
        self._ctx = multiprocessing.get_context("spawn")
        self._pool = ProcessPoolExecutor(max_workers=self.jobs, mp_context=self._ctx)
        self._pending: dict[Future, Task] = {}

    def capacity(self) -> int:
        return self.jobs

    def nodes(self) -> list[dict[str, Any]]:
        return [{"node_id": None, "address": socket.gethostname(), "cpus": self.jobs}]

    def run(self, tasks: Iterable[Task]) -> Iterator[dict[str, Any]]:
        from concurrent.futures.process import BrokenProcessPool

        todo = iter(tasks)
        window = 2 * self.jobs
        while True:
            for t in itertools.islice(todo, window - len(self._pending)):
                self._pending[self._pool.submit(run_task, t)] = t
            if not self._pending:
                return
            done, _ = wait(list(self._pending), timeout=1.0, return_when=FIRST_COMPLETED)
            broken = False
            for fut in done:
                t = self._pending.pop(fut)
                try:
                    row = fut.result()
                except BrokenProcessPool as exc:  # a worker died: this run's row, and a fresh pool for the rest
                    row, broken = error_row(t, exc, "a worker process died"), True
                except Exception as exc:
                    row = error_row(t, exc, "the task failed")
                yield row
            if broken:
                again = list(self._pending.values())
                self._pending.clear()
                self._pool.shutdown(wait=False, cancel_futures=True)
                self._pool = ProcessPoolExecutor(max_workers=self.jobs, mp_context=self._ctx)
                for t in again:
                    self._pending[self._pool.submit(run_task, t)] = t

    def close(self) -> None:
        for fut in self._pending:
            fut.cancel()
        self._pending.clear()
        self._pool.shutdown(wait=True, cancel_futures=True)


def make_executor(kind: str, address: str | None = None, jobs: int | None = None) -> RayExecutor | LocalExecutor:
    if kind == "ray":
        return RayExecutor(address, jobs)
    if kind == "local":
        return LocalExecutor(jobs)
    raise ValueError(f"executor {kind!r}: ray or local")


def wait_all(executor: Executor, tasks: list[Task], on_row: Any = None) -> list[dict[str, Any]]:
    """Every task's row, in the tasks' order (for callers that want them all: the experiments)."""
    rows: dict[str, dict[str, Any]] = {}
    t0 = time.monotonic()
    for row in executor.run(tasks):
        rows[row["run_id"]] = row
        if on_row is not None:
            on_row(row, time.monotonic() - t0)
    return [rows[t.run_id] for t in tasks]
