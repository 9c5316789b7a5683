"""numpy columns to one Arrow record batch: many entities, one `rr.send_record_batch` call.

`rr.send_columns` costs about 0.15-0.35 ms of CPU per call, almost all of it per call, not per row;
the monitor logs about a hundred entities, so one call per entity and flush would cost a CPU. A record
batch whose columns carry their entity path in Arrow metadata is turned into the same chunks by
Rerun in one call (measured: about 1 ms for 50 entities x 10 rows). NaN means "not measured in this
cycle" and becomes a null cell (no row for that entity), not a point.
"""

from __future__ import annotations

from functools import lru_cache
from typing import Any

import numpy as np
import pyarrow as pa

from hil.viz.layout import CYCLE, TIME

_SCALAR = {b"rerun:kind": b"data", b"rerun:archetype": b"rerun.archetypes.Scalars",
           b"rerun:component": b"Scalars:scalars", b"rerun:component_type": b"rerun.components.Scalar"}


@lru_cache(maxsize=4096)
def _scalar_field(path: str) -> pa.Field:
    return pa.field(f"{path}:Scalars:scalars", pa.list_(pa.float64()),
                    metadata={**_SCALAR, b"rerun:entity_path": path.encode()})


def _index(name: str) -> dict[bytes, bytes]:
    return {b"rerun:kind": b"index", b"rerun:index_name": name.encode()}


class Rows:
    """Columns over one set of cycles: add entities, then `send`."""

    def __init__(self, cycles: np.ndarray, period_s: float) -> None:
        k = np.asarray(cycles, dtype=np.int64)
        self.n = int(k.shape[0])
        ns = np.rint(k * (period_s * 1e9)).astype(np.int64)
        self.fields = [pa.field(TIME, pa.duration("ns"), nullable=False, metadata=_index(TIME)),
                       pa.field(CYCLE, pa.int64(), nullable=False, metadata=_index(CYCLE))]
        self.arrays: list[pa.Array] = [pa.array(ns, type=pa.duration("ns")), pa.array(k, type=pa.int64())]
        self.entities: set[str] = set()
        self._dense: pa.Array | None = None

    def scalars(self, path: str, values: Any) -> None:
        """One scalar per row; NaN rows are left out."""
        v = np.asarray(values, dtype=np.float64).reshape(-1)
        if v.shape[0] != self.n:
            raise ValueError(f"{path}: {v.shape[0]} values for {self.n} rows")
        ok = np.isfinite(v)
        if ok.all():  # the common case: one value in every row
            if self._dense is None:
                self._dense = pa.array(np.arange(self.n + 1, dtype=np.int32))
            arr = pa.ListArray.from_arrays(self._dense, pa.array(v))
        elif not ok.any():
            return
        else:
            offsets = np.zeros(self.n + 1, dtype=np.int32)
            np.cumsum(ok, out=offsets[1:])
            arr = pa.ListArray.from_arrays(pa.array(offsets), pa.array(v[ok]), mask=pa.array(~ok))
        path = "/" + path.lstrip("/")
        self.entities.add(path)
        self.fields.append(_scalar_field(path))
        self.arrays.append(arr)

    def component(self, path: str, column: Any) -> None:
        """A column of `rr.<Archetype>.columns(...)` (its descriptor says what it is)."""
        d = column.component_descriptor()
        meta = {b"rerun:kind": b"data", b"rerun:component": d.component.encode()}
        if d.archetype:
            meta[b"rerun:archetype"] = d.archetype.encode()
        if d.component_type:
            meta[b"rerun:component_type"] = d.component_type.encode()
        self._add(path, d.component, column.as_arrow_array(), meta)

    def add(self, path: str, component: str, arr: pa.Array, meta: dict[bytes, bytes]) -> None:
        """A column already in Arrow form (a list array, one row per cycle) with its Rerun metadata."""
        self._add(path, component, arr, meta)

    def _add(self, path: str, component: str, arr: pa.Array, meta: dict[bytes, bytes]) -> None:
        path = "/" + path.lstrip("/")
        self.entities.add(path)
        self.fields.append(pa.field(f"{path}:{component}", arr.type, metadata={**meta, b"rerun:entity_path":
                                                                                path.encode()}))
        self.arrays.append(arr)

    def send(self, rec: Any) -> None:
        if self.n == 0 or len(self.arrays) == 2:
            return
        import rerun as rr

        rr.send_record_batch(pa.RecordBatch.from_arrays(self.arrays, schema=pa.schema(self.fields)), recording=rec)
