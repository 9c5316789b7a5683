"""Tests' handle on scripts/vcan-vm: a small VM whose kernel has SocketCAN, vcan0 and vcan1 up (mtu 72).

All the VM logic (what it needs, how it boots, no network, the time limit) is in scripts/vcan-vm; this
asks it whether it can boot here (`unavailable`) and runs a command in it (`run`), taking the whole VM
down if the test's time runs out.
"""

from __future__ import annotations

import os
import signal
import subprocess
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "scripts" / "vcan-vm"
SITE = Path(__file__).resolve().parent / "vcan_vm_site"  # sitecustomize.py: the bus-choice log


def unavailable() -> str | None:
    """None if the VM can boot here, else the reason (what is missing and how to get it)."""
    try:
        done = subprocess.run([str(SCRIPT), "--check"], capture_output=True, text=True, timeout=60)
    except (OSError, subprocess.TimeoutExpired) as exc:
        return f"scripts/vcan-vm --check failed: {exc}"
    if done.returncode == 0:
        return None
    why = (done.stdout + done.stderr).strip()
    return why if done.returncode == 3 else f"scripts/vcan-vm --check exited {done.returncode}: {why}"


def run(command: list[str], rwdirs: list[Path] = (), stages: list[Path] = (), env: dict[str, str] | None = None,
        timeout_s: float = 900.0, log: Path | None = None, nice: int = 10) -> subprocess.CompletedProcess:
    """`scripts/vcan-vm` COMMAND: stdout and stderr together (also written to ``log``), its exit status.

    ``rwdirs`` and ``stages`` are the script's --rwdir and --stage folders. ``nice``: qemu's two busy
    threads yield to the tests running beside it (lockstep results do not depend on speed).
    The script kills the VM itself after ``timeout_s`` (exit 124); should it hang past that, every process
    of its session (it runs in one of its own) is killed here and TimeoutError raised.
    """
    args = ["nice", "-n", str(nice), str(SCRIPT), "--timeout", f"{timeout_s:g}"]
    for d in rwdirs:
        args += ["--rwdir", str(d)]
    for d in stages:
        args += ["--stage", str(d)]
    for k, v in (env or {}).items():
        args += ["--env", f"{k}={v}"]
    args += ["--", *command]
    proc = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                            text=True, cwd=str(ROOT), start_new_session=True)
    try:
        output, _ = proc.communicate(timeout=timeout_s + 60)
    except subprocess.TimeoutExpired:
        kill_session(proc.pid)
        output, _ = proc.communicate()
        if log is not None:
            log.write_text(output)
        raise TimeoutError(f"scripts/vcan-vm did not end {timeout_s + 60:g} s after it started; killed\n"
                           f"{output[-3000:]}") from None
    if log is not None:
        log.write_text(output)
    return subprocess.CompletedProcess(args, proc.returncode, output, "")


def kill_session(sid: int) -> None:
    """SIGKILL every process of session ``sid``: the script, `timeout` (its own process group), vng, qemu."""
    for _ in range(3):
        found = []
        for d in Path("/proc").iterdir():
            if not d.name.isdigit():
                continue
            try:
                fields = (d / "stat").read_text().rsplit(")", 1)[1].split()
            except OSError:
                continue
            if int(fields[3]) == sid:  # after ")": state, ppid, pgrp, session
                found.append(int(d.name))
        if not found:
            return
        for pid in found:
            try:
                os.kill(pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
        time.sleep(0.2)
