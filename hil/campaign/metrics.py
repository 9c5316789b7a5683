"""Metrics: dotted paths into a run's summary.json, flattened to one scalar column each.

`max_pos_error_rad` (a list, one value per joint) becomes the columns `max_pos_error_rad.0` ..
`max_pos_error_rad.5`; `deadline.torque_latency_us` (a table) its `.p50`, `.p99`, ...; `*` matches every
element of a list or table (`faults.*.detection_latency_cycles`). A path that a run's summary lacks (a run
that stopped early, a fault record of another kind) is a missing value in that row, not an error; a path
that no summary can have is refused before the campaign starts.
"""

from __future__ import annotations

from typing import Any

from hil.errors import ConfigError

Scalar = bool | int | float | str | None


def flatten(value: Any, prefix: str) -> dict[str, Scalar]:
    """Nested tables and lists to dotted scalar leaves: {"a.0": 1.0, "a.1": 2.0}."""
    if isinstance(value, dict):
        out: dict[str, Scalar] = {}
        for k, v in value.items():
            out.update(flatten(v, f"{prefix}.{k}"))
        return out
    if isinstance(value, list | tuple):
        out = {}
        for i, v in enumerate(value):
            out.update(flatten(v, f"{prefix}.{i}"))
        return out
    return {prefix: value}


def extract(summary: dict[str, Any], path: str) -> dict[str, Scalar]:
    """The columns of one metric path in one summary (none where the summary lacks it)."""
    found: dict[str, Scalar] = {}

    def walk(node: Any, parts: list[str], done: str) -> None:
        if not parts:
            found.update(flatten(node, done))
            return
        head, rest = parts[0], parts[1:]
        if head == "*":
            items = (node.items() if isinstance(node, dict)
                     else enumerate(node) if isinstance(node, list) else ())
            for k, v in items:
                walk(v, rest, f"{done}.{k}")
        elif isinstance(node, dict) and head in node:
            walk(node[head], rest, f"{done}.{head}" if done else head)
        elif isinstance(node, list) and head.isdigit() and int(head) < len(node):
            walk(node[int(head)], rest, f"{done}.{head}")

    walk(summary, path.split("."), "")
    return found


def row_metrics(summary: dict[str, Any], paths: list[str] | tuple[str, ...]) -> dict[str, Scalar]:
    out: dict[str, Scalar] = {}
    for p in paths:
        out.update(extract(summary, p))
    return out


def check_paths(paths: list[str] | tuple[str, ...], reference: dict[str, Any], *, extra_top: frozenset[str],
                any_faults: bool, defaults: tuple[str, ...]) -> list[str]:
    """The paths a campaign keeps, checked against a summary of the base config (`reference`): each must
    lead into it, part by part, as far as it has that part. `extra_top`: the top-level keys a stack run
    adds (unchecked below them); under `faults` only that some run has faults (records differ by kind).
    A default path into `faults` is dropped where no run has a fault; a user's is an error."""
    kept = []
    for path in paths:
        parts = path.split(".")
        if not path or any(not p for p in parts):
            raise ConfigError("metrics", f"{path!r} is not a dotted path into summary.json")
        if parts[0] == "faults":
            if not any_faults:
                if path in defaults:
                    continue
                raise ConfigError("metrics", f"{path!r}: no run of this campaign has a fault, so no summary has "
                                             "`faults`")
            kept.append(path)
            continue
        if parts[0] in extra_top:
            kept.append(path)
            continue
        _check(reference, parts, path)
        kept.append(path)
    return kept


def _check(node: Any, parts: list[str], path: str) -> None:
    done: list[str] = []
    for part in parts:
        if isinstance(node, dict):
            if part == "*":
                if not node:
                    return
                node = next(iter(node.values()))
            elif part in node:
                node = node[part]
            elif not node:  # a table whose keys come with the run (saturation.joints: the joints that saturated)
                return
            else:
                keys = ", ".join(sorted(node)) if len(node) <= 24 else f"{len(node)} keys"
                raise ConfigError("metrics", f"{path!r}: no summary has {'.'.join([*done, part])!r} "
                                             f"({'.'.join(done) or 'summary.json'} has {keys})")
        elif isinstance(node, list):
            if part != "*" and not part.isdigit():
                raise ConfigError("metrics", f"{path!r}: {'.'.join(done)} is a list: index it by number or *")
            if not node:
                return
            node = node[0] if part == "*" else node[min(int(part), len(node) - 1)]
        else:
            raise ConfigError("metrics", f"{path!r}: {'.'.join(done)} is a value ({node!r}), it has no {part!r}")
        done.append(part)
