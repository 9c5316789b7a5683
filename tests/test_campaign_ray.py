"""Campaigns on a local Ray (`ray.init(num_cpus=2)`), as a user runs them: every row equals a direct `hil
simulate` or `hil run` of the config `hil campaign show` gives, bit for bit; Ctrl-C keeps every finished row
and `--resume` runs only the rest; a run that fails is a row with its error; Ray stays on 127.0.0.1 with
its usage statistics off."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from conftest import ROOT, kill_group

from hil.campaign import table
from hil.campaign.metrics import row_metrics
from hil.campaign.runner import run_campaign, show
from hil.cli import main
from hil.config import CONFIGS

pytestmark = pytest.mark.stack  # Ray's processes, and the stack's, in the tests' private namespace

BASE = f'base = "{(CONFIGS / "default.toml").as_posix()}"\n'
METRICS = 'metrics = ["max_pos_error_rad", "max_vel_error_rad_s", "deadline", "exit", "cycles"]\n'


@pytest.fixture(scope="module")
def local_ray(private_netns: bool) -> Iterator[object]:
    """One local Ray of two CPUs for the module, started as `hil campaign` starts it (RayExecutor)."""
    from hil.campaign.executor import RayExecutor

    ex = RayExecutor(num_cpus=2)
    yield ex.ray
    ex.ray.shutdown()


def _same(a: object, b: object) -> bool:
    if isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b):
        return True
    return a == b


def _metric_columns(row: dict) -> dict:
    skip = {*table.LEAD, *table.TAIL, "traceback"}
    return {k: v for k, v in row.items() if k not in skip and not k.startswith(("run.", "trajectory."))}


def _assert_rows_equal_direct(out: Path, rows: list[dict], metrics: list[str], direct) -> None:  # type: ignore[no-untyped-def]
    for row in rows:
        cfg_path = out / f"direct-{row['run_id']}.json"
        cfg_path.write_text(json.dumps(show(out, row["run_id"])))
        summary = direct(cfg_path, out / f"direct-{row['run_id']}")
        want = row_metrics(summary, metrics)
        got = {k: v for k, v in _metric_columns(row).items() if v is not None or k in want}
        assert set(got) == set(want), (row["run_id"], sorted(set(got) ^ set(want)))
        bad = {k: (got[k], want[k]) for k in want if not _same(got[k], want[k])}
        assert not bad, (row["run_id"], bad)


def test_simulate_rows_equal_direct_hil_simulate(local_ray: object, tmp_path: Path) -> None:
    spec = tmp_path / "sim.toml"
    # Short steps (251 cycles) of three sizes: twelve runs in a few seconds.
    spec.write_text(BASE + 'seeds = 2\nengine = "simulate"\n' + METRICS +
                    '[axes]\n"run.scheme" = ["CT3", "IJC3"]\n"run.trajectory" = ["step"]\n'
                    '"trajectory.step_duration_s" = [0.5]\n'
                    '"trajectory.step_amplitude_rad" = { range = "linear", start = 0.05, stop = 0.15, num = 3 }\n')
    out = tmp_path / "camp"
    assert run_campaign(spec, out) == 0
    rows = table.read_table(out / table.TABLE)
    assert len(rows) == 12 and len({r["run_id"] for r in rows}) == 12
    assert all(r["status"] == 0 and r["error"] is None and r["node_id"] for r in rows)
    assert {(r["run.scheme"], round(r["trajectory.step_amplitude_rad"], 6), r["seed"]) for r in rows} == {
        (s, a, seed) for s in ("CT3", "IJC3") for a in (0.05, 0.1, 0.15) for seed in (0, 1)}

    def direct(cfg: Path, d: Path) -> dict:
        assert main(["simulate", str(cfg), "--out", str(d), "--rerun", "off"]) == 0
        return json.loads((d / "summary.json").read_text())

    metrics = ["max_pos_error_rad", "max_vel_error_rad_s", "deadline", "exit", "cycles"]
    _assert_rows_equal_direct(out, rows, metrics, direct)
    assert (out / "report.md").is_file() and list(out.glob("fig_*.png"))


def test_stack_rows_equal_direct_hil_run(local_ray: object, stack_runner, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    spec = tmp_path / "stack.toml"
    spec.write_text(BASE + 'engine = "stack"\nkeep = "all"\n' + METRICS +
                    '[axes]\n"run.trajectory" = ["step"]\n"trajectory.step_duration_s" = [0.3]\n'
                    '"run.scheme" = ["CT3", "IJC1"]\n')
    out = tmp_path / "camp"
    assert run_campaign(spec, out) == 0
    rows = table.read_table(out / table.TABLE)
    assert len(rows) == 2 and all(r["status"] == 0 and r["error"] is None for r in rows), rows
    for r in rows:  # keep = "all": each run's folder, as `hil run` wrote it
        assert r["folder"] == f"runs/{r['run_id']}" and (out / r["folder"] / "ctrl.log").is_file()

    def direct(cfg: Path, d: Path) -> dict:
        raw = json.loads(cfg.read_text())
        port = stack_runner.port_pair()  # this test's own ports (they are not in the run's id)
        raw["bus"]["ctrl"]["port"], raw["bus"]["wiring"]["port"] = port, port + 1
        cfg.write_text(json.dumps(raw))
        done = stack_runner.cli(stack_runner.args(cfg, d))
        assert done.returncode == 0, done.stdout + done.stderr
        return json.loads((d / "summary.json").read_text())

    _assert_rows_equal_direct(out, rows, ["max_pos_error_rad", "max_vel_error_rad_s", "deadline", "exit", "cycles"],
                              direct)


def test_a_failing_run_is_a_row_and_the_campaign_goes_on(local_ray: object, tmp_path: Path) -> None:
    # Four points, zipped: a good run; one whose arm file does not exist (a bad path: status 2); a crash
    # of joint_3 that the supervisor stops (its heartbeat lost after 0.2 s: status 1, it ran); one far
    # slower than the timeout (60 s of T1-like steps at 200 RK4 substeps a cycle: minutes, against 20 s;
    # the others take a second or two even on a loaded machine).
    spec = tmp_path / "fail.toml"
    spec.write_text(BASE + 'timeout_s = 20.0\n[axes]\n"run.trajectory" = ["step"]\n'
                    '"timing.heartbeat_timeout_s" = [0.2]\n'
                    '"arm.drive" = { values = ["dd_arm2.toml", "nowhere.toml", "dd_arm2.toml", "dd_arm2.toml"], '
                    'group = "p" }\n'
                    '"faults" = { values = [[], [], [{kind = "crash", node = "joint_3", at_cycle = 40}], []], '
                    'labels = ["none", "none", "crash", "none"], group = "p" }\n'
                    '"trajectory.step_duration_s" = { values = [0.2, 0.2, 3.0, 60.0], group = "p" }\n'
                    '"plant.substeps" = { values = [8, 8, 8, 200], group = "p" }\n')
    out = tmp_path / "camp"
    assert run_campaign(spec, out) == 0
    rows = {r["point"]: r for r in table.read_table(out / table.TABLE)}
    assert sorted(rows) == [0, 1, 2, 3]
    ok, bad, crash, slow = (rows[p] for p in range(4))
    assert ok["status"] == 0 and ok["error"] is None and ok["folder"] is None, ok  # keep = "failed"
    assert bad["status"] == 2 and "arm.drive" in bad["reason"] and bad["error"] is None, bad
    assert crash["status"] == 1 and crash["error"] is None and "heartbeat" in crash["reason"], crash
    assert crash["faults.0.detected_cycle"] == 40 and crash["folder"] is None  # it ran: not a failure
    assert slow["status"] is None and slow["error"].startswith("timeout") and slow["wall_s"] < 60, slow
    assert (out / slow["folder"] / "config.json").is_file()  # kept: the failed run's folder
    report = (out / "report.md").read_text()
    assert "## Failed runs" in report and f"`{bad['run_id']}`" in report and f"`{slow['run_id']}`" in report


def _journal_lines(out: Path) -> int:
    p = out / table.JOURNAL
    return len(p.read_text().splitlines()) if p.exists() else 0


def test_ctrl_c_keeps_every_row_and_resume_runs_only_the_rest(private_netns: bool, tmp_path: Path) -> None:
    spec = tmp_path / "long.toml"
    spec.write_text(BASE + 'seeds = 20\n[axes]\n"run.trajectory" = ["step"]\n"trajectory.step_duration_s" = [1.0]\n')
    out = tmp_path / "camp"
    cmd = [sys.executable, "-m", "hil.cli", "campaign", str(spec), "--out", str(out), "--jobs", "2"]
    with open(tmp_path / "first.log", "w") as log:
        proc = subprocess.Popen(cmd, cwd=str(ROOT), stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
        try:
            t_give_up = time.monotonic() + 120
            while _journal_lines(out) < 2:
                assert proc.poll() is None and time.monotonic() < t_give_up, (tmp_path / "first.log").read_text()
                time.sleep(0.05)
            os.killpg(proc.pid, signal.SIGINT)  # a terminal's Ctrl-C reaches the whole group
            rc = proc.wait(timeout=90)
        finally:
            kill_group(proc)
            proc.wait()
    assert rc == 130, (tmp_path / "first.log").read_text()
    first = [json.loads(x) for x in (out / table.JOURNAL).read_text().splitlines()]
    assert 2 <= len(first) < 20 and len({r["run_id"] for r in first}) == len(first)
    assert len(table.read_table(out / table.TABLE)) == len(first)  # the table has every finished row
    again = subprocess.run(cmd, cwd=str(ROOT), capture_output=True, text=True, timeout=300, check=False)
    assert again.returncode == 2 and "--resume" in again.stderr  # nothing recorded is overwritten
    done = subprocess.run([*cmd, "--resume"], cwd=str(ROOT), capture_output=True, text=True, timeout=300, check=False)
    assert done.returncode == 0, done.stdout + done.stderr
    rows = table.read_table(out / table.TABLE)
    assert len(rows) == 20 and len({r["run_id"] for r in rows}) == 20
    assert [r["run_id"] for r in rows[: len(first)]] == [r["run_id"] for r in first]  # kept, not run again
    assert all(r["status"] == 0 for r in rows)


def _listening() -> list[tuple[str, str]]:
    out = []
    for name in ("tcp", "tcp6"):  # Ray's servers (GCS, raylet, workers, object store, the dashboard's agent)
        for r in Path(f"/proc/self/net/{name}").read_text().splitlines()[1:]:
            f = r.split()
            if f[3] != "0A":  # LISTEN only
                continue
            out.append((name, f[1].split(":")[0]))
    return out


LOOPBACK = {"0100007F", "0000000000000000FFFF00000100007F", "00000000000000000000000001000000"}


def test_ray_stays_on_loopback_with_usage_statistics_off(local_ray) -> None:  # type: ignore[no-untyped-def]
    ray = local_ray

    @ray.remote
    def env() -> tuple[str | None, str | None]:
        return os.environ.get("RAY_USAGE_STATS_ENABLED"), ray.util.get_node_ip_address()

    stats, ip = ray.get(env.remote())
    assert stats == "0" and ip == "127.0.0.1"
    try:  # where Ray keeps it (it moved between releases)
        from ray._common.usage import usage_lib
    except ImportError:
        from ray._private.usage import usage_lib  # type: ignore[no-redef]

    assert usage_lib.usage_stats_enabled() is False
    addrs = _listening()  # this test's namespace: every socket Ray opened in it
    assert addrs and all(a in LOOPBACK for _, a in addrs), addrs
