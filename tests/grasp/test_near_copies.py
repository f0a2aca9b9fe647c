"""`grasp.vector.near_copies`: the near-copy relation the ranking and the verified grasps share."""

from __future__ import annotations

import math

import numpy as np

from grasp import quaternion as quat
from grasp.vector import near_copies


def test_a_near_copy_is_close_in_position_orientation_and_spread() -> None:
    base = np.array([0.01, 0.0, 0.05, 0.0, 0.0, 0.0, 1.0, 0.5])
    turned = base.copy()
    turned[3:7] = quat.canonical(quat.from_axis_angle([0.0, 0.0, 1.0], math.radians(4.0)))
    others = np.array(
        [
            base + [0.004, 0, 0, 0, 0, 0, 0, 0],  # 4 mm off: a copy
            base + [0.006, 0, 0, 0, 0, 0, 0, 0],  # 6 mm off: another grasp
            turned,  # 4 deg about the approach: a copy
            base + [0, 0, 0, 0, 0, 0, 0, math.radians(6.0)],  # spread 6 deg wider: another
        ]
    )
    near = near_copies(base, others, min_distance_m=0.005, min_angle_deg=5.0)
    assert near.shape == (1, 4)
    assert near[0].tolist() == [True, False, True, False]
    assert near_copies(others, others, min_distance_m=0.005, min_angle_deg=5.0).diagonal().all()
