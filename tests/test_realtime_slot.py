"""The test suite's realtime slot (tests/conftest.py): one realtime stack on the machine at a time."""

from __future__ import annotations

import fcntl
import os
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import REALTIME_LOCK, is_realtime, realtime_slot


def _free() -> bool:
    fd = os.open(REALTIME_LOCK, os.O_RDWR | os.O_CREAT, 0o666)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        return True
    except BlockingIOError:
        return False
    finally:
        os.close(fd)


def test_which_runs_take_the_slot(tmp_path: Path) -> None:
    rt = tmp_path / "rt.toml"
    rt.write_text('[run]\nmode = "realtime"\n')
    assert is_realtime(["run", "c.json", "--mode", "realtime", "--out", "x"])
    assert not is_realtime(["run", str(rt), "--mode", "lockstep"])
    assert is_realtime(["run", str(rt), "--out", "x"])  # the config says so
    assert not is_realtime(["run", "--out", "x"])  # configs/default.toml: lockstep
    assert not is_realtime(["simulate", str(rt)]) and not is_realtime(["run", str(tmp_path / "missing.toml")])


def test_a_child_holds_the_slot_until_it_exits() -> None:
    with realtime_slot() as fd:
        child = subprocess.Popen([sys.executable, "-c", "import sys; sys.stdin.read()"], stdin=subprocess.PIPE,
                                 pass_fds=(fd,))
    try:
        assert not _free()  # the parent's fd is closed, the child's copy holds the lock
    finally:
        child.communicate(b"")
    assert child.returncode == 0 and _free()


def test_the_slot_waits_for_its_holder(monkeypatch: pytest.MonkeyPatch) -> None:
    import conftest

    monkeypatch.setattr(conftest, "REALTIME_WAIT_S", 0.2)
    with realtime_slot(), pytest.raises(pytest.fail.Exception, match=r"was held for 0\.2 s"), realtime_slot():
        pass
