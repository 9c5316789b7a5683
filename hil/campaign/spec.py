"""A campaign spec (TOML): a base run config, axes over its dotted keys, seeds, metrics, what to keep.

    base = "../default.toml"          # the run config every run starts from (relative to the spec)
    engine = "simulate"               # or "stack"; `hil campaign --engine` overrides it
    seeds = 3                         # runs per point, run.seed = seed_start, seed_start + 1, ... (or a list)
    combine = "grid"                  # the axes' groups crossed ("grid") or side by side ("zip")
    keep = "failed"                   # which run folders come back to DIR/runs/: "none", "failed", "all"
    metrics = ["max_pos_error_rad", "deadline.miss_rate"]   # dotted paths into summary.json

    [axes]
    "run.scheme" = ["CT3", "IJC3"]                                              # values
    "trajectory.time_scale" = { range = "linear", start = 1.0, stop = 2.0, num = 5 }
    "plant.mass_error" = { random = "uniform", low = 0.0, high = 0.1, draws = 50, group = "plant" }

An axis is a list of values, or a table: `values` (with `labels`, the names the table and the report
show, for values that are tables such as a `faults` list); `range` = "linear" | "log" from `start` to
`stop` in `num` points; or `random` = "uniform" | "loguniform" from `low` to `high`, `draws` values, drawn
per element for a list key, `relative = true` to scale the base config's value by the draw. Axes with the
same `group` are zipped (equal lengths); the groups, and each axis without one, are crossed (`combine =
"grid"`) or zipped (`"zip"`). The draws are seeded by `random_seed`: the same spec gives the same runs.

Every key is checked before any run starts; a bad one exits 2 naming it (`axes."run.scheme"`, `seeds`).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from hil.errors import ConfigError, config_error_from_validation

ENGINES = ("simulate", "stack")
KEEP = ("none", "failed", "all")
# What a row holds unless the spec says otherwise: the tracking, the deadlines, the bus and every fault's
# detection (`*` matches every element of a list).
DEFAULT_METRICS = (
    "max_pos_error_rad",
    "max_vel_error_rad_s",
    "deadline.misses",
    "deadline.miss_rate",
    "deadline.torque_latency_us.p99",
    "faults.*.detected_cycle",
    "faults.*.detection_latency_cycles",
    "faults.*.safe_state_cycle",
    "faults.*.stopped_at_cycle",
)


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, strict=True)


class ValuesAxis(_Strict):
    values: list[Any] = Field(min_length=1)
    labels: list[str] | None = None
    group: str | None = None

    @model_validator(mode="after")
    def _labels(self) -> ValuesAxis:
        if self.labels is not None and len(self.labels) != len(self.values):
            raise ValueError(f"labels: {len(self.labels)} labels for {len(self.values)} values")
        return self


class RangeAxis(_Strict):
    range: Literal["linear", "log"]
    start: float
    stop: float
    num: int = Field(ge=1, le=100_000)
    integer: bool = False  # round each point to a whole number (an int key)
    group: str | None = None

    @model_validator(mode="after")
    def _ends(self) -> RangeAxis:
        for key in ("start", "stop"):
            if not math.isfinite(getattr(self, key)):
                raise ValueError(f"{key}: must be finite")
        if self.range == "log" and (self.start <= 0 or self.stop <= 0):
            raise ValueError("start: a log range needs start and stop > 0")
        return self


class RandomAxis(_Strict):
    random: Literal["uniform", "loguniform"]
    low: float | list[float]
    high: float | list[float]
    draws: int = Field(ge=1, le=1_000_000)
    relative: bool = False  # the draw scales the base config's value (per element): "friction x0.5 to x2"
    group: str | None = None

    @model_validator(mode="after")
    def _bounds(self) -> RandomAxis:
        lows, highs = _listed(self.low), _listed(self.high)
        if len(lows) != len(highs) and 1 not in (len(lows), len(highs)):
            raise ValueError(f"high: {len(highs)} bounds for {len(lows)} in low")
        n = max(len(lows), len(highs))
        for lo, hi in zip(lows * n if len(lows) == 1 else lows, highs * n if len(highs) == 1 else highs, strict=True):
            if not (math.isfinite(lo) and math.isfinite(hi)) or hi < lo:
                raise ValueError(f"high: [{lo}, {hi}] is not a finite interval")
            if self.random == "loguniform" and lo <= 0:
                raise ValueError(f"low: a loguniform draw needs low > 0, got {lo}")
        return self


def _listed(x: float | list[float]) -> list[float]:
    return x if isinstance(x, list) else [x]


Axis = ValuesAxis | RangeAxis | RandomAxis
AXIS_KINDS: dict[str, type[BaseModel]] = {"values": ValuesAxis, "range": RangeAxis, "random": RandomAxis}


class CampaignSpec(_Strict):
    base: str = "default.toml"
    engine: Literal[ENGINES] = "simulate"  # type: ignore[valid-type]
    seeds: int | list[int] = 1
    seed_start: int = Field(0, ge=0, le=65535)
    combine: Literal["grid", "zip"] = "grid"
    keep: Literal[KEEP] = "failed"  # type: ignore[valid-type]
    metrics: list[str] = Field(default_factory=lambda: list(DEFAULT_METRICS), min_length=1)
    # One run, at most (wall clock): past it the run is a row with its error, and the campaign goes on.
    timeout_s: float = Field(600.0, gt=0.0, le=86_400.0)
    random_seed: int = Field(0, ge=0)
    # What a task declares to Ray. A lockstep stack keeps two CPUs busy (9 processes and the tap, whose
    # wake-ups overlap: 94-95 % of this 2-CPU machine in `hil bench loop`; two stacks at once on it ran
    # 10 % more runs a minute than one, `hil bench campaign`), so two; a simulate run is one Python thread.
    # A task never asks for more than the largest node has (a 1-CPU laptop still runs stacks).
    stack_cpus: float = Field(2.0, gt=0.0, le=64.0)
    simulate_cpus: float = Field(1.0, gt=0.0, le=64.0)
    axes: dict[str, Axis] = Field(default_factory=dict)
    # The report: the metric whose threshold draws a boundary on a two-axis map, and the threshold.
    report: ReportSection | None = None
    # Where relative paths resolve from (the spec's folder); set by load_spec.
    spec_dir: str = Field(default=".", exclude=True)

    @model_validator(mode="after")
    def _seeds(self) -> CampaignSpec:
        if isinstance(self.seeds, int):
            if not 1 <= self.seeds <= 100_000:
                raise ValueError(f"seeds: {self.seeds} outside 1..100000")
            if self.seed_start + self.seeds - 1 > 65535:
                last = self.seed_start + self.seeds - 1
                raise ValueError(f"seeds: seed_start + seeds passes run.seed's 65535 ({last})")
        else:
            if not self.seeds or len(set(self.seeds)) != len(self.seeds):
                raise ValueError("seeds: a list of distinct run seeds, at least one")
            for s in self.seeds:
                if not 0 <= s <= 65535:
                    raise ValueError(f"seeds: {s} outside 0..65535 (run.seed)")
        for i, o in enumerate(self.report.orderings if self.report else ()):
            for side in ("lower", "higher"):
                for key in getattr(o, side):
                    if key not in self.axes:
                        raise ValueError(f"report.orderings.{i}.{side}: {key!r} is not an axis of this campaign")
        for key in self.axes:
            if not key or any(not part for part in key.split(".")):
                raise ValueError(f"axes: {key!r} is not a dotted config key")
            if key == "run.seed":
                raise ValueError("axes: run.seed is the campaign's `seeds`, not an axis")
        return self

    @property
    def seed_list(self) -> list[int]:
        if isinstance(self.seeds, int):
            return list(range(self.seed_start, self.seed_start + self.seeds))
        return list(self.seeds)

    @property
    def base_path(self) -> Path:
        """`base` from the spec's folder, else from the project's configs/."""
        from hil.config import CONFIGS

        local = Path(self.spec_dir) / self.base
        if local.exists() or Path(self.base).is_absolute():
            return local.resolve()
        return (CONFIGS / self.base).resolve()


class Ordering(_Strict):
    """A claim that one metric is lower under one set of axis values than under another, everything else
    equal: how often it holds over the campaign, and by what margin (higher / lower)."""

    name: str = Field(min_length=1)
    metric: str = Field(min_length=1)  # a column: "max_pos_error_rad.1" (joint 2)
    lower: dict[str, Any] = Field(min_length=1)  # axis key -> value: {"run.scheme" = "CT3"}
    higher: dict[str, Any] = Field(min_length=1)


class ReportSection(_Strict):
    # The two-axis map's boundary: where `metric` crosses `threshold` (or the run stopped, when `stops`).
    metric: str = "max_pos_error_rad"
    threshold: float = 0.1
    stops: bool = True
    orderings: list[Ordering] = Field(default_factory=list)


CampaignSpec.model_rebuild()


def parse_spec(raw: dict, spec_dir: Path | str = ".") -> CampaignSpec:
    """The spec from its TOML tables; every error a ConfigError naming its key (an axis as `axes."KEY"`)."""
    raw = dict(raw)
    axes = raw.pop("axes", {})
    if not isinstance(axes, dict):
        raise ConfigError("axes", "must be a table of dotted config keys")
    parsed: dict[str, Axis] = {}
    for key, table in axes.items():
        name = f'axes."{key}"'
        if isinstance(table, list):  # shorthand for { values = [...] }
            table = {"values": table}
        if not isinstance(table, dict):
            raise ConfigError(name, f"a list of values or a table (values, range or random), got {table!r}")
        kinds = [k for k in AXIS_KINDS if k in table]
        if len(kinds) != 1:
            raise ConfigError(name, "give one of values, range or random" if not kinds
                              else f"give one of values, range or random, not {' and '.join(kinds)}")
        try:
            parsed[key] = AXIS_KINDS[kinds[0]].model_validate(table)  # type: ignore[assignment]
        except ValidationError as exc:
            raise _named(config_error_from_validation(exc, prefix=f"{name}.")) from exc
    try:
        return CampaignSpec.model_validate({**raw, "axes": parsed, "spec_dir": str(spec_dir)})
    except ValidationError as exc:
        raise _named(config_error_from_validation(exc)) from exc


_UNION_TAGS = {"int", "float", "list[int]", "list[float]"}


def _named(err: ConfigError) -> ConfigError:
    """pydantic puts the union member it tried into the path (`seeds.int`): the key is `seeds`."""
    head, sep, tail = err.key.rpartition(".")
    while sep and (tail in _UNION_TAGS or (tail.isdigit() and head.endswith((".low", ".high", "seeds")))):
        err = ConfigError(head, err.message)
        head, sep, tail = err.key.rpartition(".")
    return err


def load_spec(path: str | Path) -> CampaignSpec:
    from hil.config import read_toml

    path = Path(path)
    raw = read_toml(path, "no such campaign spec")
    if "spec_dir" in raw:
        raise ConfigError("spec_dir", "unknown key")
    return parse_spec(raw, path.resolve().parent)
