"""The coupling docs/paper.md "CT3's joint 1" rests on: under CT an unmodeled torque moves each joint
by D^-1 delta_tau / kp (quasi-static), and at home D^-1 moves joint 2 further than joint 1 whichever
joint the torque is on. If the arm model changes, that section's argument and numbers must be redone."""

from __future__ import annotations

import numpy as np
import pytest

from hil.arm import kernels
from hil.config import load_config
from hil.sim.reference import load_run


def test_ct_moves_joint2_further_than_joint1():
    arm = load_run(load_config())[1]
    D = np.zeros((arm.n, arm.n))
    kernels.mass_matrix_py(arm.P, arm.workspace().W, np.zeros(arm.n), D)
    Di = np.linalg.inv(D)
    assert Di[0, 0] == pytest.approx(0.315, abs=5e-4)
    assert Di[0, 1] == pytest.approx(-0.673, abs=5e-4)
    assert Di[1, 1] == pytest.approx(1.941, abs=5e-4)
    kp1, kp2 = arm.kp[0], arm.kp[1]
    # joint 2's error over joint 1's, for a torque on joint 1 alone and on joint 2 alone
    assert abs(Di[1, 0] / kp2) / abs(Di[0, 0] / kp1) == pytest.approx(1.47, abs=0.01)
    assert abs(Di[1, 1] / kp2) / abs(Di[0, 1] / kp1) == pytest.approx(1.99, abs=0.01)
    # 0.02 rad on both joints at once, opposite signs or the same: the torques it takes
    need = [D[:2, :2] @ np.array([0.02 * kp1, s * 0.02 * kp2]) for s in (-1, 1)]
    assert need[0] == pytest.approx([4.89, 1.10], abs=0.01)
    assert need[1] == pytest.approx([14.79, 5.74], abs=0.01)
