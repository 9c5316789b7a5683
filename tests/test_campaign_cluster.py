"""A campaign on a two-node Ray cluster, started as docs/campaigns.md says: `ray start --head` on one host,
`ray start --address` on the other, `hil campaign SPEC --address HEAD:PORT` on the head. The hosts are two
network namespaces joined by a veth pair inside the tests' private one (tests/test_multihost.py's
`two_hosts`): Ray's servers bind to the hosts' own addresses there, and nothing else exists to reach.

The rows must show runs on both nodes, and the table must equal a one-node run of the same spec.
"""

from __future__ import annotations

import os
import signal
import subprocess
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from conftest import ROOT
from test_multihost import Host, two_hosts  # noqa: F401 (a fixture)

from hil.campaign import table
from hil.campaign.runner import run_campaign
from hil.config import CONFIGS

pytestmark = pytest.mark.stack

RAY = str(ROOT / ".venv" / "bin" / "ray")
HIL = str(ROOT / ".venv" / "bin" / "hil")
HEAD_PORT = 6390
SPEC = (f'base = "{(CONFIGS / "default.toml").as_posix()}"\nseeds = 6\n'
        'metrics = ["max_pos_error_rad", "max_vel_error_rad_s", "deadline", "exit"]\n'
        '[axes]\n"run.trajectory" = ["step"]\n"trajectory.step_duration_s" = [0.4]\n'
        '"run.scheme" = ["CT3", "IJC3"]\n')
ENV = {**os.environ, "RAY_USAGE_STATS_ENABLED": "0"}


def _in_netns(host: Host) -> list[int]:
    """Every process in a host's network namespace (Ray's daemons leave their parents: found by namespace)."""
    want = os.readlink(host.netns)
    pids = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit() and int(d.name) != host.holder.pid:
            try:
                if os.readlink(d / "ns" / "net") == want:
                    pids.append(int(d.name))
            except OSError:
                continue
    return pids


def _ray(host: Host, *args: str, log: Path) -> None:
    with open(log, "a") as fh:
        done = subprocess.run(host.command([RAY, *args]), stdout=fh, stderr=subprocess.STDOUT, env=ENV,
                              timeout=180, check=False)
    assert done.returncode == 0, log.read_text()[-3000:]


@pytest.fixture
def cluster(two_hosts: dict[str, Host], tmp_path: Path) -> Iterator[dict[str, Host]]:  # noqa: F811
    a, b = two_hosts["a"], two_hosts["b"]
    log = tmp_path / "ray.log"
    try:
        # The head on host a, one CPU, no dashboard, on a's address; its temp dir of its own (a short path:
        # Ray's sockets live under it).
        _ray(a, "start", "--head", f"--node-ip-address={a.address}", f"--port={HEAD_PORT}", "--num-cpus=1",
             "--include-dashboard=false", "--disable-usage-stats", f"--temp-dir=/tmp/rh{os.getpid()}", log=log)
        _ray(b, "start", f"--address={a.address}:{HEAD_PORT}", f"--node-ip-address={b.address}", "--num-cpus=1",
             "--disable-usage-stats", log=log)
        yield two_hosts
    finally:
        for h in (b, a):
            for pid in _in_netns(h):
                try:
                    os.kill(pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
        t_give_up = time.monotonic() + 10
        while any(_in_netns(h) for h in (a, b)) and time.monotonic() < t_give_up:
            time.sleep(0.1)


def _hex4(addr: str) -> str:
    return "".join(f"{int(x):02X}" for x in reversed(addr.split(".")))


def _listening(host: Host) -> set[str]:
    """The addresses of every listening TCP socket in a host's namespace (hex, as /proc shows them)."""
    out = set()
    for name in ("tcp", "tcp6"):
        for r in Path(f"/proc/{host.holder.pid}/net/{name}").read_text().splitlines()[1:]:
            f = r.split()
            if f[3] == "0A":
                out.add(f[1].split(":")[0])
    return out


def _metrics(row: dict) -> dict:
    skip = {"wall_s", "host", "node_id", "pid", "folder", "traceback"}
    return {k: v for k, v in row.items() if k not in skip}


def test_a_campaign_on_two_nodes_equals_one_node(cluster: dict[str, Host], tmp_path: Path) -> None:
    a = cluster["a"]
    spec = tmp_path / "spec.toml"
    spec.write_text(SPEC)
    out = tmp_path / "two"
    with open(tmp_path / "campaign.log", "w") as log:
        done = subprocess.run(a.command([HIL, "campaign", str(spec), "--out", str(out),
                                         "--address", f"{a.address}:{HEAD_PORT}"]),
                              cwd=str(ROOT), stdout=log, stderr=subprocess.STDOUT, env=ENV, timeout=600, check=False)
    assert done.returncode == 0, (tmp_path / "campaign.log").read_text()[-4000:]
    two = {r["run_id"]: r for r in table.read_table(out / table.TABLE)}
    assert len(two) == 12 and all(r["status"] == 0 and r["error"] is None for r in two.values())
    assert len({r["node_id"] for r in two.values()}) == 2  # runs on both nodes
    nodes = {n["address"] for n in __import__("json").loads((out / table.CAMPAIGN).read_text())["nodes"]}
    assert nodes == {cluster["a"].address, cluster["b"].address}
    # Every server Ray opened listens on the host's own address or its loopback, or (Ray's GCS and raylet on a
    # cluster node, which Ray offers no option to narrow) on every address of the host's namespace, which has
    # only lo and its end of the veth pair: nothing else to be reached from.
    for h in cluster.values():
        wild = {"00000000", "0" * 32}
        mine = {_hex4(h.address), _hex4("127.0.0.1"), f"0000000000000000FFFF0000{_hex4(h.address)}",
                f"0000000000000000FFFF0000{_hex4('127.0.0.1')}"} | wild
        got = _listening(h)
        assert got and got <= mine, (h.name, got - mine)
        assert h.interfaces() == {"lo", h.veth}
    # The same spec on one node (a process pool here): the same rows, bit for bit.
    assert run_campaign(spec, tmp_path / "one", executor="local", jobs=2) == 0
    one = {r["run_id"]: r for r in table.read_table(tmp_path / "one" / table.TABLE)}
    assert set(one) == set(two)
    for rid in one:
        assert _metrics(one[rid]) == _metrics(two[rid]), rid
