"""The README's recipe "Spreading the stack over hosts", followed as a user would, stays true.

A shared config holds the run; each host's config names it as `base` and sets only its own bus address
and `hop_limit = 1`; the roles start with `hil node ROLE --config HOST.toml --out DIR`, the supervisor last.
The two hosts are two network namespaces joined by a veth pair, 4 roles in one and 5 in the other, so
both buses cross the link. Every node's traces must equal a one-host `hil run` of the shared config bit for
bit (lockstep), and so must their merge, under seeded encoder noise and a babbling node.

Nothing may leave the machine. The test runs only inside the private network namespace that
`private_netns` moved pytest into (as root). From there it starts two holder processes in namespaces
of their own (`unshare --net`), makes the veth pair and moves one end into each; the namespace the test
runs in then has lo alone, each holder's has lo and its veth end, with routes only on that end, and the
veth's peer is the other holder. The holders get SIGKILL when this process dies (setpriv --pdeathsig),
and the kernel deletes both namespaces and the veth pair with them: no `ip netns` names, nothing left.
"""

from __future__ import annotations

import json
import os
import shutil
import socket
import subprocess
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from conftest import ROOT, _hil_command, kill_group, run_diagnostics, skip_or_fail

from hil.config import load_config
from hil.sim import trace
from hil.sim.reference import simulate

pytestmark = pytest.mark.stack

TOOLS = ("unshare", "nsenter", "setpriv", "ip")  # util-linux and iproute2 (scripts/setup --test)
PREFIX = 30
HOSTS = {  # host: (veth end, its address, the roles it runs, in start order)
    "a": ("hilva", "10.77.0.1", ("dynamics", "joint_1", "joint_2", "supervisor")),
    "b": ("hilvb", "10.77.0.2", ("plant", "joint_3", "joint_4", "joint_5", "joint_6")),
}
NODE_TIMEOUT_S = 150.0

# The run: seeded encoder noise and a babbling node (CAN timing model) too, which every host must draw alike.
SHARED = """\
# stack.toml: the run, the same on every host.
[run]
trajectory = "step"
seed = 11
[trajectory]
step_duration_s = 0.2
[plant]
encoder_noise_counts = 2.0
[[faults]]
kind = "babble"
node = "joint_3"
at_cycle = 30
cycles = 10
every_us = 100.0
[bus.ctrl]
interface = "udp_multicast"
port = {port}
[bus.wiring]
interface = "udp_multicast"
port = {port1}
"""

HOST = """\
# host_{name}.toml: the shared run, on this host's interface.
base = "stack.toml"
[bus.ctrl]
interface_address = "{address}"
hop_limit = 1
[bus.wiring]
interface_address = "{address}"
hop_limit = 1
"""


# -- the two hosts -------------------------------------------------------------------------------------

@dataclass
class Host:
    name: str
    veth: str
    address: str
    roles: tuple[str, ...]
    holder: subprocess.Popen

    @property
    def netns(self) -> str:
        return f"/proc/{self.holder.pid}/ns/net"

    def command(self, argv: list[str]) -> list[str]:
        """argv in this host's namespace, SIGKILLed should this process die."""
        return ["setpriv", "--pdeathsig", "KILL", "nsenter", f"--net={self.netns}", "--", *argv]

    def ip(self, *args: str) -> None:
        _run(self.command(["ip", *args]))

    def interfaces(self) -> set[str]:
        return set(_net_dev(self.holder.pid))

    def routes(self) -> list[list[str]]:
        with open(f"/proc/{self.holder.pid}/net/route") as fh:
            return [line.split() for line in fh.readlines()[1:]]


def _run(argv: list[str]) -> None:
    done = subprocess.run(argv, capture_output=True, text=True, timeout=30, check=False)
    if done.returncode:
        raise OSError(f"{' '.join(argv)}: {done.stderr.strip()}")


def _net_dev(pid: int | str) -> dict[str, tuple[int, int]]:
    """Interface -> (packets received, packets sent) in the network namespace of process pid."""
    with open(f"/proc/{pid}/net/dev") as fh:
        rows = [line.split(":", 1) for line in fh.readlines()[2:]]
    return {name.strip(): (int(v.split()[1]), int(v.split()[9])) for name, v in rows}


def _outer_interfaces() -> set[str]:
    return {name for _, name in socket.if_nameindex()}


def _holder() -> subprocess.Popen:
    """A process that only holds a network namespace of its own."""
    p = subprocess.Popen(["setpriv", "--pdeathsig", "KILL", "unshare", "--net", "--", "sleep", "3600"],
                         start_new_session=True, stdin=subprocess.DEVNULL)
    mine, t_give_up = os.readlink("/proc/self/ns/net"), time.monotonic() + 10.0
    while True:
        try:
            if os.readlink(f"/proc/{p.pid}/ns/net") != mine:
                return p
        except FileNotFoundError:
            pass
        if p.poll() is not None or time.monotonic() > t_give_up:
            raise OSError(f"unshare --net did not make a namespace (exit status {p.poll()})")
        time.sleep(0.01)


@pytest.fixture
def two_hosts(private_netns: bool) -> Iterator[dict[str, Host]]:
    """Hosts a and b: two namespaces joined by a veth pair, inside pytest's private namespace."""
    if not private_netns:
        skip_or_fail("needs root: the two hosts are network namespaces made inside a private one")
    missing = [t for t in TOOLS if shutil.which(t) is None]
    if missing:
        skip_or_fail(f"needs {', '.join(missing)} (util-linux, iproute2) to make two namespaces and a veth pair")
    assert os.environ.get("HIL_NETNS") == "1" and _outer_interfaces() == {"lo"}
    hosts: dict[str, Host] = {}
    try:
        for name, (veth, address, roles) in HOSTS.items():
            hosts[name] = Host(name, veth, address, roles, _holder())
        a, b = hosts["a"], hosts["b"]
        try:
            _run(["ip", "link", "add", a.veth, "type", "veth", "peer", "name", b.veth])
        except OSError as exc:
            skip_or_fail(f"cannot make a veth pair here: {exc}")
        assert _outer_interfaces() <= {"lo", a.veth, b.veth}
        for h in hosts.values():
            _run(["ip", "link", "set", h.veth, "netns", str(h.holder.pid)])
            h.ip("link", "set", "lo", "up")
            h.ip("addr", "add", f"{h.address}/{PREFIX}", "dev", h.veth)
            h.ip("link", "set", h.veth, "up")
            h.ip("route", "add", "224.0.0.0/4", "dev", h.veth)
        # The namespace around the hosts has nothing but lo; each host has lo and its end of the veth,
        # and routes only on that end (no default route): whatever a node sends, the other host gets.
        assert _outer_interfaces() == {"lo"}
        for h in hosts.values():
            assert h.interfaces() == {"lo", h.veth}, h.name
            assert {r[0] for r in h.routes()} == {h.veth}, h.routes()
            assert "00000000" not in {r[1] for r in h.routes()}, f"{h.name} has a default route"
        yield hosts
    finally:
        for h in hosts.values():
            kill_group(h.holder)
            h.holder.wait(10)
        for veth in {v for v, _, _ in HOSTS.values()} & _outer_interfaces():  # made, not moved (a failed setup)
            subprocess.run(["ip", "link", "del", veth], capture_output=True, check=False)
        assert _outer_interfaces() == {"lo"}  # the veth pair went with the namespaces


# -- the recipe ----------------------------------------------------------------------------------------

def _bitwise_equal(got: np.ndarray, want: np.ndarray) -> bool:
    return got.dtype == want.dtype and got.shape == want.shape and got.tobytes() == want.tobytes()


def _first_difference(got: np.ndarray, want: np.ndarray) -> str:
    if got.shape != want.shape or got.dtype != want.dtype:
        return f"{got.dtype}{got.shape} against {want.dtype}{want.shape}"
    where = np.argwhere(~np.isclose(got, want, rtol=0, atol=0, equal_nan=True))
    return f"first at {where[:5].tolist()}"


def _start_nodes(hosts: dict[str, Host], cfg_dir: Path, work: Path) -> list[tuple[str, subprocess.Popen]]:
    """Every host's roles, as the README says: the supervisor (on host a) last."""
    procs = []
    for name in ("b", "a"):
        h = hosts[name]
        for role in h.roles:
            argv = [*_hil_command(), "node", role, "--config", str(cfg_dir / f"host_{name}.toml"),
                    "--out", str(work / f"out_{name}")]
            with open(work / f"{name}_{role}.log", "w") as log:
                procs.append((role, subprocess.Popen(h.command(argv), cwd=str(ROOT), stdout=log,
                                                     stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                                     start_new_session=True)))
    return procs


def _wait_all(procs: list[tuple[str, subprocess.Popen]], work: Path) -> dict[str, int]:
    """Until every node is done; the first to fail (or the time limit) takes the others down."""
    t_give_up = time.monotonic() + NODE_TIMEOUT_S
    try:
        while time.monotonic() < t_give_up:
            codes = [p.poll() for _, p in procs]
            if None not in codes or any(c for c in codes if c is not None):
                break
            time.sleep(0.1)
    finally:
        for _, p in procs:
            kill_group(p)
            p.wait(10)
    codes = {role: p.returncode for role, p in procs}
    if set(codes.values()) != {0}:
        logs = "\n".join(f"--- {f.name}\n{f.read_text(errors='replace')[-2000:]}" for f in sorted(work.glob("*.log")))
        pytest.fail(f"hil node exit codes {codes} (negative: killed, after the first failure or "
                    f"{NODE_TIMEOUT_S:g} s)\n{logs}")
    return codes


def test_the_stack_over_two_hosts_equals_one_host_bit_for_bit(two_hosts: dict[str, Host], stack_runner,
                                                               tmp_path: Path) -> None:
    cfg_dir, work = tmp_path / "configs", tmp_path / "hosts"
    cfg_dir.mkdir()
    work.mkdir()
    port = stack_runner.port_pair()
    (cfg_dir / "stack.toml").write_text(SHARED.format(port=port, port1=port + 1))
    for name, h in two_hosts.items():
        (cfg_dir / f"host_{name}.toml").write_text(HOST.format(name=name, address=h.address))

    # The one-host run of the shared config, here on 127.0.0.1 with hop limit 0.
    one = tmp_path / "one"
    done = stack_runner.cli(stack_runner.args(cfg_dir / "stack.toml", one))
    (tmp_path / "one.stdout.txt").write_text(done.stdout + done.stderr)
    assert done.returncode == 0, run_diagnostics(one)

    before = {name: _net_dev(h.holder.pid)[h.veth] for name, h in two_hosts.items()}
    _wait_all(_start_nodes(two_hosts, cfg_dir, work), work)

    # Frames crossed the veth both ways (and on both buses, or the run could not have ended: joint_1 on a
    # reads the plant's encoders on b, joint_3 on b the supervisor's SYNC on a); each node's buses were on
    # its host's address (its record says so).
    for name, h in two_hosts.items():
        rx, tx = (after - b for after, b in zip(_net_dev(h.holder.pid)[h.veth], before[name], strict=True))
        assert rx > 0 and tx > 0, (name, rx, tx)
    n = json.loads((one / "summary.json").read_text())["cycles"]
    parts = []
    for name, h in two_hosts.items():
        for role in h.roles:
            rec = json.loads((work / f"out_{name}" / "nodes" / f"{role}.json").read_text())
            one_rec = json.loads((one / "nodes" / f"{role}.json").read_text())
            assert (rec["cycles"], rec["state"], rec["bad_frames"]) == (n, "STOP", 0), (role, rec)
            for key in ("misses", "miss_policy"):
                assert rec[key] == one_rec[key], (role, key)
            for bus in rec["bus"].values():
                if "channel" in bus:
                    assert bus["interface"] == "udp_loopback" and f"via {h.address} " in bus["channel"], bus
            got = trace.load(work / f"out_{name}" / "nodes" / f"{role}.npz")
            want = trace.load(one / "nodes" / f"{role}.npz")
            assert set(got) == set(want), role
            for key in sorted(want):
                assert _bitwise_equal(got[key], want[key]), f"{role} {key}: {_first_difference(got[key], want[key])}"
            parts.append(got)

    # Merged as `hil run` merges them, they are the one-host traces.npz, and `hil simulate`'s.
    merged, whole = trace.merge(parts), trace.load(one / trace.TRACES_FILE)
    assert set(merged) == set(whole)
    for key in sorted(whole):
        assert _bitwise_equal(merged[key], whole[key]), f"{key}: {_first_difference(merged[key], whole[key])}"
    ref = simulate(load_config(cfg_dir / "stack.toml")).arrays
    assert {"q_true", "enc", "code", "u", "tau_ct"} <= set(ref) & set(merged)
    for key in sorted(set(ref) & set(merged)):
        assert _bitwise_equal(merged[key], ref[key]), f"{key}: {_first_difference(merged[key], ref[key])}"
    # The run had its noise and its fault: joint 2 is held (its counts are the noise alone), and the
    # babbler's cycles missed the coprocessor's deadline.
    assert len(set(merged["enc_true"][:20, 1].tolist())) > 2
    assert np.flatnonzero(merged["miss"].any(axis=1)).tolist() == list(range(30, 40))
