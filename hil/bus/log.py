"""Bus logs in candump -L format (DIR/<bus>.log), readable by can-utils and python-can.

candump text is chosen over .blf/.asc because it is written line by line: with the file line-buffered,
every frame reaches the kernel as soon as it is logged, so a crashed or SIGKILLed logger loses nothing
(a .blf is only written on stop and is empty after SIGKILL).
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import can


def open_log_writer(path: str | Path, channel: str = "can0", line_buffered: bool = True) -> can.Listener:
    """A listener writing every frame to ``path`` (truncated); ``channel`` labels frames without one.

    Line-buffered by default: one write(2) per frame. With ``line_buffered=False`` the caller flushes
    (``flush_log``) after each batch of frames it logs, one write(2) a batch.
    Call ``stop()`` on it (or use it as a context manager) to close the file.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    file = path.open("w", buffering=1 if line_buffered else 1 << 20, encoding="ascii")
    return can.CanutilsLogWriter(file, channel=channel)


def flush_log(writer: can.Listener) -> None:
    """Hand what a writer has buffered to the kernel (it then survives a crash of this process)."""
    writer.file.flush()  # type: ignore[attr-defined]


def read_log(path: str | Path) -> Iterator[can.Message]:
    """The frames of a candump log (``path`` must end in .log), in file order; FD, BRS and direction kept."""
    with can.LogReader(Path(path)) as reader:
        yield from reader
