"""A campaign's record: DIR/rows.jsonl, one line per finished run (appended and flushed as each finishes,
so that Ctrl-C, a crash or a kill of the driver loses no finished row), and DIR/results.parquet, the same
rows as a table (written anew, atomically, every few seconds and at the end).

`--resume` reads the journal: the ids in it are done.
"""

from __future__ import annotations

import json
import math
import time
from pathlib import Path
from typing import Any

JOURNAL = "rows.jsonl"
TABLE = "results.parquet"
PLAN = "plan.jsonl"
CAMPAIGN = "campaign.json"
WRITE_EVERY_S = 5.0

# The columns every row has, first, in this order (then the axes, then the metrics).
LEAD = ("run_id", "point", "seed")
TAIL = ("engine", "status", "reason", "error", "wall_s", "host", "node_id", "pid", "folder")


def read_journal(out: Path) -> list[dict[str, Any]]:
    """The rows recorded so far (a last line cut short by a kill is dropped: its run was not finished)."""
    path = out / JOURNAL
    if not path.exists():
        return []
    rows = []
    for line in path.read_text().splitlines():
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError:
            continue
    return rows


class Journal:
    def __init__(self, out: Path, rows: list[dict[str, Any]], axes: list[str]) -> None:
        self.out = out
        self.rows = list(rows)
        self.axes = axes
        self._fh = open(out / JOURNAL, "a")  # for the campaign's life: closed in close()
        self._written = 0.0

    def append(self, row: dict[str, Any]) -> None:
        self._fh.write(json.dumps(row, default=_jsonable, allow_nan=True) + "\n")
        self._fh.flush()
        self.rows.append(row)
        if time.monotonic() - self._written > WRITE_EVERY_S:
            self.write_table()

    def write_table(self) -> Path:
        write_table(self.out / TABLE, self.rows, self.axes)
        self._written = time.monotonic()
        return self.out / TABLE

    def close(self) -> None:
        self._fh.close()
        self.write_table()


def columns(rows: list[dict[str, Any]], axes: list[str]) -> list[str]:
    seen: dict[str, None] = {}
    for r in rows:
        for k in r:
            seen.setdefault(k, None)
    metrics = sorted(k for k in seen if k not in LEAD and k not in TAIL and k not in axes and k != "traceback")
    return [*LEAD, *axes, *TAIL, *metrics, "traceback"]


def write_table(path: Path, rows: list[dict[str, Any]], axes: list[str]) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    arrays, names = [], []
    for col in columns(rows, axes):
        values = [r.get(col) for r in rows]
        try:
            arr = pa.array(values)
        except (pa.ArrowInvalid, pa.ArrowTypeError):  # mixed kinds (numbers and text): as text
            arr = pa.array([None if v is None else json.dumps(v, default=_jsonable) for v in values])
        if pa.types.is_null(arr.type) and col in (*axes, "status", "wall_s"):
            arr = arr.cast(pa.float64())
        arrays.append(arr)
        names.append(col)
    table = pa.Table.from_arrays(arrays, names=names)
    tmp = path.with_suffix(".parquet.tmp")
    pq.write_table(table, tmp)
    tmp.replace(path)


def read_table(path: Path) -> list[dict[str, Any]]:
    import pyarrow.parquet as pq

    return pq.read_table(path).to_pylist()


def _jsonable(x: object) -> object:
    import numpy as np

    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, float) and not math.isfinite(x):
        return None
    raise TypeError(f"not JSON: {type(x).__name__}")
