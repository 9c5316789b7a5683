"""The plant's seeded noise: a function of (seed, cycle, joint) alone, standard normal."""

from __future__ import annotations

import numpy as np

from hil.plant.noise import gaussian, uniform


def test_the_same_arguments_give_the_same_draw_in_any_order() -> None:
    keys = [(s, k, j) for s in (0, 1, 65535) for k in (0, 1, 2, 1 << 20) for j in range(6)]
    first = [gaussian(*a) for a in keys]
    again = [gaussian(*a) for a in reversed(keys)][::-1]
    assert first == again
    assert len(set(first)) == len(first)  # and different arguments give different draws


def test_draws_are_standard_normal_and_uniform() -> None:
    g = np.array([gaussian(7, k, j) for k in range(20_000) for j in range(6)])
    assert abs(g.mean()) < 0.02 and abs(g.std() - 1.0) < 0.02  # 120 000 draws: sigma of the mean 0.003
    assert abs(np.mean(np.abs(g) < 1.0) - 0.6827) < 0.005
    u = np.array([uniform(7, k, 0) for k in range(50_000)])
    assert 0.0 < u.min() and u.max() <= 1.0 and abs(u.mean() - 0.5) < 0.005
