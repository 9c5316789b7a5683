"""Seeded noise as a function of (seed, cycle, channel): the same draw however often, and in
whatever order, a value is read.

The plant publishes its encoders again and again while it waits for the run to start, and the
stack and the one-process reference do not read them the same number of times; a sequential
generator would then give the two different noise from cycle 0 on. A counter-based draw
(splitmix64, as in numpy's SeedSequence mixing) keyed on the cycle and the joint does not care.
"""

from __future__ import annotations

import math

_M = (1 << 64) - 1


def _mix(x: int) -> int:
    x = (x + 0x9E3779B97F4A7C15) & _M
    x = ((x ^ (x >> 30)) * 0xBF58476D1CE4E5B9) & _M
    x = ((x ^ (x >> 27)) * 0x94D049BB133111EB) & _M
    return x ^ (x >> 31)


def uniform(seed: int, cycle: int, channel: int, stream: int = 0) -> float:
    """A uniform draw in (0, 1], the same for the same arguments."""
    h = _mix(_mix(_mix(_mix(seed & _M) ^ (stream & _M)) ^ (cycle & _M)) ^ (channel & _M))
    return ((h >> 11) + 1) * (1.0 / (1 << 53))


def gaussian(seed: int, cycle: int, channel: int, stream: int = 0) -> float:
    """A standard normal draw (Box-Muller), the same for the same arguments."""
    u1 = uniform(seed, cycle, channel, 2 * stream)
    u2 = uniform(seed, cycle, channel, 2 * stream + 1)
    return math.sqrt(-2.0 * math.log(u1)) * math.cos(2.0 * math.pi * u2)
