"""A spec's runs: its axes' values, their groups crossed or zipped, times the seeds, each an effective config.

Every run is named by its id, a hash of its effective config (the seed is in it, `run.seed`; the bus
ports are not: they are the executor's), so that the same run has the same id in any campaign, on any
host, and `--resume` knows what is done.
"""

from __future__ import annotations

import hashlib
import itertools
import json
import math
import zlib
from dataclasses import dataclass
from typing import Any

import numpy as np

from hil.campaign.spec import CampaignSpec, RandomAxis, RangeAxis, ValuesAxis
from hil.config import RunConfig, load_config, parse_config
from hil.errors import ConfigError


@dataclass(frozen=True)
class Run:
    """One run of the campaign: its id, its point (a combination of axis values) and seed, and the
    effective config (`dump_config`'s JSON form, which `hil run` and `hil simulate` read)."""

    run_id: str
    point: int
    seed: int
    labels: dict[str, Any]  # axis key -> what the table and the report show (the value, or its label)
    config: dict[str, Any]

    def plan_row(self) -> dict[str, Any]:
        return {"run_id": self.run_id, "point": self.point, "seed": self.seed, "labels": self.labels,
                "config": self.config}


@dataclass(frozen=True)
class AxisValues:
    key: str
    values: list[Any]
    labels: list[Any]
    group: str | None


def run_id(config: dict[str, Any]) -> str:
    """The run's id: the first 16 hex digits of the SHA-1 of its effective config, bus ports left out."""
    raw = json.loads(json.dumps(config))
    raw.pop("base_dir", None)
    for bus in (raw.get("bus") or {}).values():
        if isinstance(bus, dict):
            bus.pop("port", None)
    return hashlib.sha1(json.dumps(raw, sort_keys=True, separators=(",", ":")).encode()).hexdigest()[:16]


def get_dotted(raw: Any, key: str) -> Any:
    node = raw
    for part in key.split("."):
        node = _child(node, part, key)
    return node


def set_dotted(raw: dict[str, Any], key: str, value: Any) -> None:
    """raw[a][b][c] = value for key "a.b.c" (a list index for a list: "faults.0.probability"); the key must
    name a config key that exists (the dumped config holds every key)."""
    *path, leaf = key.split(".")
    node: Any = raw
    for part in path:
        node = _child(node, part, key)
    if isinstance(node, list):
        node[_index(node, leaf, key)] = value
    elif isinstance(node, dict) and leaf in node:
        node[leaf] = value
    else:
        raise ConfigError(f'axes."{key}"', f"no such config key ({leaf!r} is not a key of {_where(key, leaf)})")


def _child(node: Any, part: str, key: str) -> Any:
    if isinstance(node, list):
        return node[_index(node, part, key)]
    if isinstance(node, dict) and part in node:
        return node[part]
    raise ConfigError(f'axes."{key}"', f"no such config key ({part!r} is not a key of {_where(key, part)})")


def _index(node: list, part: str, key: str) -> int:
    if not part.isdigit() or int(part) >= len(node):
        raise ConfigError(f'axes."{key}"', f"{part!r}: the base config's list has {len(node)} element(s), "
                                           f"indexed 0..{len(node) - 1}")
    return int(part)


def _where(key: str, part: str) -> str:
    head = key[: key.index(part)].rstrip(".") if part in key else ""
    return head or "the config"


def axis_values(key: str, axis: Any, base_raw: dict[str, Any], random_seed: int) -> AxisValues:
    """One axis's values (and labels), from its spec and, for random draws, the base config's value."""
    name = f'axes."{key}"'
    if isinstance(axis, ValuesAxis):
        labels = axis.labels or [_label(v) for v in axis.values]
        return AxisValues(key, list(axis.values), list(labels), axis.group)
    if isinstance(axis, RangeAxis):
        pts = (np.linspace(axis.start, axis.stop, axis.num) if axis.range == "linear"
               else np.geomspace(axis.start, axis.stop, axis.num))
        vals: list[Any] = [round(float(x)) for x in pts] if axis.integer else [float(x) for x in pts]
        return AxisValues(key, vals, list(vals), axis.group)
    assert isinstance(axis, RandomAxis)
    base_value = get_dotted(base_raw, key)
    per_element = isinstance(base_value, list)
    n = len(base_value) if per_element else 1
    lows, highs = (np.broadcast_to(np.asarray(b, dtype=float), (n,)) if _fits(b, n) else None
                   for b in (axis.low, axis.high))
    if lows is None or highs is None:
        raise ConfigError(f"{name}.low", f"bounds for {n} element(s) (the base config's {key} has {n}), "
                                         "or one for all")
    if axis.relative and not ((per_element and all(isinstance(v, int | float) for v in base_value))
                              or isinstance(base_value, int | float)):
        raise ConfigError(f"{name}.relative", f"the base config's {key} is {base_value!r}, not a number to scale")
    # Seeded by the campaign's random_seed and the key (not the axis's place in the spec): the same spec
    # draws the same values, and adding an axis does not move the others' draws.
    rng = np.random.default_rng([random_seed, zlib.crc32(key.encode())])
    u = rng.random((axis.draws, n))
    if axis.random == "uniform":
        draws = lows + (highs - lows) * u
    else:
        draws = np.exp(np.log(lows) + (np.log(highs) - np.log(lows)) * u)
    if axis.relative:
        draws = draws * np.asarray(base_value if per_element else [base_value], dtype=float)
    out = [[float(x) for x in row] if per_element else float(row[0]) for row in draws]
    return AxisValues(key, out, list(out), axis.group)


def _fits(b: float | list[float], n: int) -> bool:
    return not isinstance(b, list) or len(b) in (1, n)


def _label(v: Any) -> Any:
    """A value as the table shows it: a scalar or a list of numbers as it is, anything else as compact JSON."""
    if isinstance(v, str | int | float | bool):
        return v
    if isinstance(v, list) and all(isinstance(x, int | float) and not isinstance(x, bool) for x in v):
        return v
    return json.dumps(v, separators=(",", ":"), sort_keys=True)


def points(spec: CampaignSpec, axes: list[AxisValues]) -> list[list[tuple[AxisValues, int]]]:
    """The points: for each, (axis, index into its values). Axes of one group zip; groups cross ("grid") or
    zip ("zip")."""
    groups: dict[str, list[AxisValues]] = {}
    for i, ax in enumerate(axes):
        groups.setdefault(ax.group if ax.group is not None else f"\0{i}", []).append(ax)
    for name, members in groups.items():
        _same_length(members, f"the axes of group {name!r}" if not name.startswith("\0") else "")
    blocks = list(groups.values())
    if not blocks:
        return [[]]
    if spec.combine == "zip":
        _same_length([b[0] for b in blocks], "combine = \"zip\": the axes")
        n = len(blocks[0][0].values)
        return [[(ax, i) for block in blocks for ax in block] for i in range(n)]
    combos = itertools.product(*(range(len(b[0].values)) for b in blocks))
    return [[(ax, i) for block, i in zip(blocks, combo, strict=True) for ax in block] for combo in combos]


def _same_length(members: list[AxisValues], what: str) -> None:
    lengths = {ax.key: len(ax.values) for ax in members}
    if len(set(lengths.values())) > 1:
        key = next(iter(lengths))
        raise ConfigError(f'axes."{key}"', f"{what} zip, so they need as many values each; they have "
                          + ", ".join(f"{k}: {n}" for k, n in lengths.items()))


def expand(spec: CampaignSpec, base: RunConfig | None = None) -> list[Run]:
    """Every run of the spec, in order: point by point, each point's seeds in turn. Each effective config
    is validated (a bad value exits 2 naming the axis and the key); what needs the arm and its files (a
    per-joint list of the wrong length, a missing URDF) is each run's own check, and its row's error."""
    base = base or load_config(spec.base_path)
    base_raw = base.model_dump(mode="json")
    axes = [axis_values(k, a, base_raw, spec.random_seed) for k, a in spec.axes.items()]
    runs: list[Run] = []
    seen: dict[str, int] = {}
    for p, combo in enumerate(points(spec, axes)):
        raw = json.loads(json.dumps(base_raw))
        for ax, i in combo:
            set_dotted(raw, ax.key, ax.values[i])
        labels = {ax.key: ax.labels[i] for ax, i in combo}
        for seed in spec.seed_list:
            cfg_raw = json.loads(json.dumps(raw))
            cfg_raw["run"]["seed"] = seed
            # Lockstep: a campaign's rows must not depend on the machine's speed (the same spec, the same rows).
            cfg_raw["run"]["mode"] = "lockstep"
            cfg_raw["base_dir"] = base.base_dir
            try:
                cfg = parse_config(cfg_raw, source="campaign")
            except ConfigError as exc:
                where = ", ".join(f"{k} = {_short(v)}" for k, v in labels.items()) or "the base config"
                raise ConfigError(exc.key, f"{exc.message} (at point {p}: {where})") from exc
            eff = cfg.model_dump(mode="json")
            eff["base_dir"] = cfg.base_dir
            rid = run_id(eff)
            if rid in seen:
                raise ConfigError("axes", f"points {seen[rid]} and {p} give the same run (seed {seed}): two axis "
                                          "values are equal, or an axis sets what another does")
            seen[rid] = p
            runs.append(Run(rid, p, seed, labels, eff))
    return runs


def _short(v: Any) -> str:
    text = json.dumps(v) if not isinstance(v, str) else v
    return text if len(text) <= 40 else text[:37] + "..."


def count(spec: CampaignSpec) -> int:
    """How many runs the spec has, without building them."""
    sizes: dict[str, int] = {}
    for i, (_k, a) in enumerate(spec.axes.items()):
        n = len(a.values) if isinstance(a, ValuesAxis) else a.num if isinstance(a, RangeAxis) else a.draws
        sizes.setdefault(a.group if a.group is not None else f"\0{i}", n)
    if spec.combine == "zip":
        return (next(iter(sizes.values())) if sizes else 1) * len(spec.seed_list)
    return math.prod(sizes.values()) * len(spec.seed_list)
