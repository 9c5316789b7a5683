"""`hil bench campaign`: the arithmetic (rates, Ray's overhead, scaling, the first row) on canned blocks, a
block's timing with a fake executor, the option's checks, and one small real run (Ray, the pool, the stack).

The real run checks the JSON's shape only: no speed is asserted (the shared VM decides it as much as the code).
"""

from __future__ import annotations

import io
import json
import subprocess
import sys
import time
from pathlib import Path

import pytest
from rich.console import Console

from hil.bench import campaign as bc
from hil.bench.figures import result_json


def _batch(engine: str, workers: int, row_s: list[float], task_s: float = 1.0, bad: int = 0) -> bc.Batch:
    rows = [{"run_id": f"r{i}", "status": 0, "reason": "run complete", "error": None, "wall_s": task_s}
            for i in range(len(row_s))]
    for r in rows[:bad]:
        r.update(status=None, reason="timeout", error="timeout: the run took longer than 300 s")
    return bc.Batch(engine, workers, list(row_s), rows)


def _block(name: str, ex: str, w: int, sim_span: float, stack_span: float, first: float = 5.0,
           startup: float = 3.0, bad_stack: int = 0) -> bc.Block:
    """Four runs of each engine, the last row at the span, the others evenly before it."""
    def times(span: float) -> list[float]:
        return [span * k / 4 for k in (1, 2, 3, 4)]

    b = bc.Block(name, ex, w, startup_s=startup, first_row_s=first, first_task_s=1.5)
    b.batches = {"simulate": _batch("simulate", w, times(sim_span), task_s=0.4),
                 "stack": _batch("stack", w, times(stack_span), task_s=1.8, bad=bad_stack)}
    return b


def canned(stack_ray: float = 4.1, bad_stack: int = 0) -> list[bc.Block]:
    """The default schedule: ray-2, local-2, ray-1, local-2, ray-2."""
    return [_block("ray-2 #1", "ray", 2, 2.5, stack_ray, first=10.0, startup=8.0, bad_stack=bad_stack),
            _block("local-2 #1", "local", 2, 2.0, 4.0, first=3.0, startup=0.1),
            _block("ray-1", "ray", 1, 4.0, 8.0, first=7.0, startup=5.0),
            _block("local-2 #2", "local", 2, 2.0, 4.0, first=5.0, startup=0.1),
            _block("ray-2 #2", "ray", 2, 2.5, stack_ray, first=12.0, startup=9.0)]


def figs(blocks: list[bc.Block]) -> dict:
    return {f.key: f for f in bc.evaluate(blocks)}


# --- the arithmetic -----------------------------------------------------------------------------------


def test_rates_pooled_and_overhead_and_scaling_helpers() -> None:
    assert bc.rate_per_min(4, 4.0) == 60.0
    assert bc.rate_per_min(0, 4.0) is None and bc.rate_per_min(3, None) is None and bc.rate_per_min(3, 0.0) is None
    a, b = _batch("stack", 2, [1.0, 2.0, 3.0]), _batch("stack", 2, [1.0, 5.0])
    assert bc.pooled([a, b]) == (5, 8.0) and bc.pooled([]) is None
    assert bc.pooled_rate([a, b]) == pytest.approx(5 / 8 * 60)
    assert bc.time_per_run([a, b]) == pytest.approx(8 / 5)
    assert bc.overhead([a], [b]) == pytest.approx((3 / 3) / (5 / 2) - 1)  # Ray 1.0 s per run, the pool 2.5 s
    assert bc.overhead([a], []) is None
    assert bc.scaling(60.0, 96.0) == pytest.approx(0.8) and bc.scaling(None, 1.0) is None


def test_a_batch_its_rate_task_time_and_time_beyond() -> None:
    b = _batch("simulate", 2, [1.1, 1.0, 2.2, 2.0], task_s=0.9)  # rows in the order they came
    assert b.n == 4 and b.span_s == 2.2 and b.rate == pytest.approx(4 / 2.2 * 60)
    assert b.mean_task_s == pytest.approx(0.9)
    assert b.beyond_task_s == pytest.approx(2.2 * 2 / 4 - 0.9)
    assert b.failures == []
    rec = b.record()
    assert rec["runs"] == 4 and rec["row_s"] == [1.1, 1.0, 2.2, 2.0] and rec["runs_per_min"] == b.rate


def test_figures_on_canned_blocks() -> None:
    f = figs(canned())
    assert list(f) == list(bc.CAMPAIGN_TARGETS)
    # 1 worker: ray-1's batches; 2 workers: the two ray-2 blocks pooled (8 runs / 5 s, 8 runs / 8.2 s)
    assert f["campaign_simulate_runs_per_min_1"].value == pytest.approx(60.0)
    assert f["campaign_stack_runs_per_min_1"].value == pytest.approx(30.0)
    assert f["campaign_simulate_runs_per_min_2"].value == pytest.approx(96.0)
    assert f["campaign_stack_runs_per_min_2"].value == pytest.approx(8 / 8.2 * 60)
    assert "8 runs in 5.0 s over 2 blocks; task 0.40 s mean" in f["campaign_simulate_runs_per_min_2"].text
    # Ray's time per run / the pool's - 1, at 2 workers: simulate 0.625 / 0.5, stack 1.025 / 1.0
    assert f["campaign_ray_overhead_simulate"].value == pytest.approx(0.25)
    ov = f["campaign_ray_overhead_stack"]
    assert ov.value == pytest.approx(0.025) and ov.met is True and ov.target_value == 0.05
    assert ov.to_json()["rounds"] == pytest.approx([0.025, 0.025])  # each ray-2 block against its neighbour
    assert f["campaign_ray_overhead_simulate"].met is None  # a reference: the target is on stack runs
    # scaling: the rate at 2 / (2 x the rate at 1)
    assert f["campaign_scaling_simulate"].value == pytest.approx(96.0 / 120.0)
    assert f["campaign_scaling_stack"].value == pytest.approx((8 / 8.2 * 60) / 60.0)
    # the first row: the mean over the 2-worker blocks (ray-1's is not among them)
    assert f["campaign_first_row_s_ray"].value == pytest.approx(11.0)
    assert f["campaign_first_row_s_local"].value == pytest.approx(4.0)
    assert "start-up 8.50 s" in f["campaign_first_row_s_ray"].text
    assert f["campaign_first_row_s_ray"].to_json()["blocks"] == [10.0, 12.0]
    assert all(x.met is None for k, x in f.items() if k != "campaign_ray_overhead_stack")


def test_overhead_over_target_and_a_failed_run() -> None:
    ov = figs(canned(stack_ray=4.4))["campaign_ray_overhead_stack"]
    assert ov.value == pytest.approx(0.1) and ov.met is False
    f = figs(canned(bad_stack=1))
    ov = f["campaign_ray_overhead_stack"]
    assert ov.met is False and ov.why == "ray-2 #1: 1 stack run(s) failed"
    assert f["campaign_stack_runs_per_min_2"].to_json()["note"] == ov.why
    assert bc.Block.record(canned(bad_stack=1)[0])["batches"]["stack"]["failures"] == [
        "r0: timeout: the run took longer than 300 s"]  # which run, and why: in the JSON's blocks
    assert "failed" in f["campaign_stack_runs_per_min_2"].why  # no verdict, but said
    assert not f["campaign_simulate_runs_per_min_2"].why  # the other engine's figures stand


def test_a_block_that_did_not_start() -> None:
    blocks = canned()
    blocks[1] = bc.Block("local-2 #1", "local", 2, error="OSError: no")
    f = figs(blocks)
    ov = f["campaign_ray_overhead_stack"]
    assert ov.met is False and "local-2 #1: OSError: no" in ov.why
    assert ov.value == pytest.approx(4.1 * 2 / 8 / (4.0 / 4) - 1)  # what ran, the failure beside it
    assert f["campaign_first_row_s_local"].value == pytest.approx(5.0)
    assert "OSError" in f["campaign_first_row_s_local"].why


def test_schedule_is_a_palindrome_and_quick_one_round() -> None:
    assert bc.schedule(False) == [("ray-2 #1", "ray", 2), ("local-2 #1", "local", 2), ("ray-1", "ray", 1),
                                  ("local-2 #2", "local", 2), ("ray-2 #2", "ray", 2)]
    assert bc.schedule(True) == [("ray-2", "ray", 2), ("local-2", "local", 2), ("ray-1", "ray", 1)]


# --- a block's timing, with a fake executor ---------------------------------------------------------------


class FakeExecutor:
    name = "fake"

    def __init__(self, delay: float) -> None:
        self.delay, self.closed = delay, False

    def nodes(self) -> list[dict]:
        return [{"node_id": None, "address": "here", "cpus": 2}]

    def run(self, tasks):  # type: ignore[no-untyped-def]
        for t in tasks:
            time.sleep(self.delay)
            yield {"run_id": t, "status": 0, "error": None, "reason": None, "wall_s": self.delay, "folder": b"x"}

    def close(self) -> None:
        self.closed = True


def test_run_block_times_from_the_submission(monkeypatch: pytest.MonkeyPatch) -> None:
    from hil.campaign import executor

    made: list[FakeExecutor] = []

    def make(kind: str, address: object, jobs: int) -> FakeExecutor:
        assert (kind, address, jobs) == ("ray", None, 2)
        time.sleep(0.05)  # the start-up
        made.append(FakeExecutor(0.02))
        return made[-1]

    monkeypatch.setattr(executor, "make_executor", make)
    journal = io.StringIO()
    tasks = {"warm": ["w0", "w1", "w2"], "simulate": ["s0", "s1", "s2"], "stack": ["k0", "k1"]}
    b = bc.run_block("ray-2", "ray", 2, tasks, journal)
    assert b.error is None and made[0].closed
    assert b.startup_s >= 0.05 and b.first_row_s >= b.startup_s + 0.02 and b.first_task_s == 0.02
    sim, stack = b.batches["simulate"], b.batches["stack"]
    assert sim.n == 3 and stack.n == 2  # the warm-up: one run per worker, not in the batches
    assert sim.row_s == sorted(sim.row_s) and 0.06 <= sim.span_s < 1.0  # from the submission, not the start
    assert all("folder" not in r for r in sim.rows)
    lines = [json.loads(x) for x in journal.getvalue().splitlines()]
    assert [x["run_id"] for x in lines] == ["s0", "s1", "s2", "k0", "k1"] and lines[0]["block"] == "ray-2"


def test_run_block_keeps_going_when_the_executor_fails(monkeypatch: pytest.MonkeyPatch) -> None:
    from hil.campaign import executor

    def make(kind: str, address: object, jobs: int) -> FakeExecutor:
        raise RuntimeError("ray would not start")

    monkeypatch.setattr(executor, "make_executor", make)
    b = bc.run_block("ray-1", "ray", 1, {"warm": [], "simulate": [], "stack": []}, io.StringIO())
    assert b.error == "RuntimeError: ray would not start" and b.batches == {} and b.wall_s is not None


# --- the task list ------------------------------------------------------------------------------------


def test_the_task_list_is_a_campaigns(tmp_path: Path) -> None:
    specs = bc.write_specs(tmp_path, 3, quick=False)
    tasks = bc.bench_tasks(specs)
    assert [t.engine for t in tasks["simulate"]] == ["simulate"] * 3 and [t.engine for t in tasks["stack"]] == [
        "stack"] * 3
    assert [t.config["run"]["seed"] for t in tasks["stack"]] == [1, 2, 3]
    assert [t.run_id for t in tasks["simulate"]] == [t.run_id for t in tasks["stack"]]  # the same runs
    assert {t.config["run"]["trajectory"] for t in tasks["stack"]} == {"T1"}
    assert {t.config["run"]["scheme"] for t in tasks["stack"]} == {"CT3"}
    assert len(tasks["warm"]) == 2 and not {t.run_id for t in tasks["warm"]} & {t.run_id for t in tasks["simulate"]}
    assert all(t.keep == "none" and t.timeout_s == bc.TIMEOUT_S for ts in tasks.values() for t in ts)
    (tmp_path / "q").mkdir()
    quick = bc.bench_tasks(bc.write_specs(tmp_path / "q", 1, quick=True))
    (t,) = quick["stack"]
    assert t.config["run"]["trajectory"] == "step" and t.config["trajectory"]["step_duration_s"] == 0.2


# --- options, printing, JSON ------------------------------------------------------------------------------


def test_runs_must_be_at_least_one(capsys: pytest.CaptureFixture[str]) -> None:
    from hil.cli import main

    for bad in ("0", "-2", "x"):
        with pytest.raises(SystemExit) as exc:
            main(["bench", "campaign", "--runs", bad])
        assert exc.value.code == 2
        assert "--runs" in capsys.readouterr().err
    with pytest.raises(ValueError, match="--runs 0"):
        bc.main(runs=0)


@pytest.mark.parametrize("width", [80, 100])
def test_tables_are_not_cut(width: int) -> None:
    con = Console(file=io.StringIO(), width=width, color_system=None)
    bc.print_results(con, "hil bench campaign: CT3 on T1", bc.evaluate(canned(bad_stack=1)), canned(bad_stack=1))
    out = con.file.getvalue()  # type: ignore[attr-defined]
    assert "…" not in out and max(len(line) for line in out.splitlines()) <= width
    for text in ("overhead", "first", "scaling", "#2", "block", "failed", "96.0", "2.5%", "11.00"):
        assert text in out, text


def test_json_shape() -> None:
    blocks = canned()
    doc = json.loads(json.dumps(result_json(bc.evaluate(blocks), {"nproc": 2}, {b.name: [] for b in blocks},
                                            {"blocks": [b.record() for b in blocks]}), default=float))
    for key in bc.CAMPAIGN_TARGETS:
        assert {"value", "target", "target_value", "met", "unit"} <= set(doc[key]), key
    assert doc["campaign_ray_overhead_stack"]["target_value"] == 0.05
    assert [b["name"] for b in doc["blocks"]] == [b.name for b in blocks]


# --- the real thing ------------------------------------------------------------------------------------


@pytest.mark.stack
def test_bench_campaign_json(tmp_path: Path, private_netns: bool) -> None:
    """`hil bench campaign --runs 1 --quick --json PATH` for real: a local Ray of 2 CPUs, a process pool of
    2, a Ray of 1, each a warm-up and one simulate and one stack run of a 0.2 s step (about 60 s on a loaded
    2-core machine). Every figure present and positive (the overhead a number); no speed asserted."""
    path = tmp_path / "bench.json"
    done = subprocess.run([sys.executable, "-m", "hil.cli", "bench", "campaign", "--runs", "1", "--quick", "--json",
                           str(path)], capture_output=True, text=True, timeout=300, check=False)
    assert done.returncode == 0, done.stdout + done.stderr
    doc = json.loads(path.read_text())
    for key in bc.CAMPAIGN_TARGETS:
        e = doc[key]
        assert {"value", "target", "target_value", "met", "unit"} <= set(e), key
        assert isinstance(e["value"], (int, float)), (key, e, done.stdout)
        if "overhead" not in key:  # a ratio - 1: either sign
            assert e["value"] > 0, (key, e)
    assert doc["campaign_ray_overhead_stack"]["met"] in (True, False)
    assert doc["schedule"] == ["ray-2", "local-2", "ray-1"] and doc["quick"] is True
    for b in doc["blocks"]:
        assert b["error"] is None and not b["warm_failures"], b
        for engine in ("simulate", "stack"):
            assert b["batches"][engine]["runs"] == 1 and not b["batches"][engine]["failures"], b
    for m in ("cpu_model", "nproc", "kernel", "python", "loadavg_before", "cpu_busy_before", "cpu_busy_during"):
        assert m in doc["machine"], m
    assert doc["nodes"]["ray-2"][0]["address"] == "127.0.0.1"
    assert len(Path(doc["rows"]).read_text().splitlines()) == 6
    assert "…" not in done.stdout
