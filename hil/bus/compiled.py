"""Per-frame pack and decode functions generated from the DBC, for the 2 ms path.

cantools can generate C code from a DBC; this does the same for Python. For each frame that
`hil.bus.codec` packs with one `struct` (every frame tools/make_dbc.py writes), it writes a
short function with the frame's signals, their range checks and its E2E checksum inline, and
compiles it once. The generic loops over a frame's fields cost about as much again as the
`struct` call itself (measured here: a JOINT_STATE packed in 1.1 us, decoded in 1.2 us, against
about 0.5 us each compiled). The DBC stays the one definition: nothing here names a frame.

The generated functions only take the common case. Whenever a value needs anything else (a
float for an integer signal that is not integral, a value off its range, a wrong length or a
checksum that does not match), `pack` hands the frame to the codec's generic path and `decode`
returns None, and the generic path then converts it or raises the FrameError that names the
signal: the results, and the errors, are the generic path's exactly.
"""

from __future__ import annotations

import math
import struct
from binascii import crc_hqx
from collections.abc import Callable
from typing import Any

Packer = Callable[[tuple], bytes]
Decoder = Callable[[bytes], Any]  # the frame, or None: the generic path decides


def _literal(x: float) -> str:
    return repr(float(x)) if math.isfinite(x) else ("_INF" if x > 0 else "-_INF")


def compile_pack(name: str, fields: tuple, packer: struct.Struct, crc: tuple[int, int] | None,
                 length: int, natural: tuple[tuple[float, float], ...], slow: Packer) -> Packer:
    """`fields`: (name, lo, hi, is_int) in packing order; `natural`: what each wire type carries
    (struct itself refuses an integer outside it, and the generic path then names the signal)."""
    args = [f"v{i}" for i in range(len(fields))]
    lines = [f"def pack_{name}(f):", f"    {', '.join(args)}{',' if len(args) == 1 else ''} = f"]
    ns: dict[str, Any] = {"_slow": slow, "_INF": math.inf, "_error": struct.error, "_crc": crc_hqx}
    last = len(fields) - 1 if crc is not None else len(fields)  # the checksum's value is computed
    for i, (_, lo, hi, is_int) in enumerate(fields[:last]):
        if is_int:
            # An integral float (a DAC code from numpy) is the integer; anything else is the generic path's.
            lines.append(f"    if v{i}.__class__ is not int:")
            lines.append(f"        if v{i}.__class__ is not float or not v{i}.is_integer(): return _slow(f)")
            lines.append(f"        v{i} = int(v{i})")
            if (lo, hi) != natural[i]:
                lines.append(f"    if not {_literal(lo)} <= v{i} <= {_literal(hi)}: return _slow(f)")
        else:
            lines.append(f"    if not {_literal(lo)} <= v{i} <= {_literal(hi)}: return _slow(f)")  # NaN too
    if crc is None:
        ns["_p"] = packer.pack
        body = f"_p({', '.join(args)})"
        lines += ["    try:", f"        return {body}", "    except _error:", "        return _slow(f)"]
    else:
        off, seed = crc
        fmt = packer.format.rstrip("x")
        head = struct.Struct(fmt[:-1])  # the signals before the checksum, with any padding between them
        if head.size != off:
            raise ValueError(f"{name}: the checksum is not where the layout puts it")
        ns["_p"], ns["_tail"] = head.pack, bytes(length - off - 2)
        lines += ["    try:", f"        d = _p({', '.join(args[:last])})", "    except _error:",
                  "        return _slow(f)", f"    return d + _crc(d, {seed}).to_bytes(2, 'little') + _tail"]
    exec(compile("\n".join(lines), f"<pack {name}>", "exec"), ns)
    return ns[f"pack_{name}"]


def compile_decode(name: str, cls: type, packer: struct.Struct, crc: tuple[int, int] | None, length: int,
                   checks: tuple[tuple[int, float, float], ...]) -> Decoder:
    """`checks`: (index, lo, hi) of the signals whose DBC range is narrower than their wire type's."""
    ns: dict[str, Any] = {"_u": packer.unpack, "_crc": crc_hqx, "_new": tuple.__new__, "_cls": cls, "_INF": math.inf}
    lines = [f"def decode_{name}(data):", f"    if len(data) != {length}: return None"]
    if crc is not None:
        off, seed = crc
        lines.append(f"    if _crc(data[:{off}], {seed}) != data[{off}] | data[{off + 1}] << 8: return None")
    lines.append("    v = _u(data)")
    for i, lo, hi in checks:
        lines.append(f"    if not {_literal(lo)} <= v[{i}] <= {_literal(hi)}: return None")
    lines.append("    return _new(_cls, v)")
    exec(compile("\n".join(lines), f"<decode {name}>", "exec"), ns)
    return ns[f"decode_{name}"]


def never(data: bytes) -> None:
    """The decoder of a frame without a `struct` layout: always the generic path (cantools)."""
    return None
