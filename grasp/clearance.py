"""A fast geometric pre-filter: does the open hand stay above the table?

The sampler decodes many candidate grasps; those that would put the palm or a finger
through the table are certain failures in the trial (design.md section 6, steps 2 and 3:
`collision_pregrasp`, `collision_approach`), so they are dropped before anyone simulates
them. The test is a set of points on the open hand, in `F_grip`, at the grasp's spread:

- the palm's front rim (the palm surface is the plane z = -GRIP_FRAME_OFFSET_M) and its
  back rim (PALM_DEPTH_M further back), circles of PALM_RADIUS_M (the simulated palm is a
  cylinder of that radius and depth, `sim_worker.gripper`); `table_clearance_m` takes each
  rim whole (its lowest point in closed form), `hand_points` samples it;
- the three finger bases (the proximal joints, `grasp.gripper.finger_bases`);
- the three open fingertips (the links straight along +z, PROXIMAL + DISTAL from the base).

A grasp passes when every point is above the table plane (`a*x + b*y + c*z + d > margin`)
both at the grasp pose and at the pre-grasp pose (moved back PRE_GRASP_DISTANCE_M along the
approach axis). Points are on the links' centre lines: a grasp that passes can still graze
the table with a link's side, which the trial catches; a grasp that fails cannot succeed.

Everything is vectorised numpy over a batch of grasps; no simulator is involved.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

from grasp import quaternion as quat
from grasp.gripper import (
    DISTAL_LENGTH_M,
    GRIP_FRAME_OFFSET_M,
    KNUCKLE_LENGTH_M,
    PALM_DEPTH_M,
    PALM_RADIUS_M,
    PRE_GRASP_DISTANCE_M,
    PROXIMAL_LENGTH_M,
    SPREAD_AXIS_OFFSET_M,
)

FloatArray = NDArray[np.float64]

PALM_RIM_POINTS = 12
"""Samples per palm rim circle in `hand_points` (for plots and tests); between two samples
the circle dips at most PALM_RADIUS_M * (1 - cos 15 deg), 1.5 mm, lower."""

OPEN_FINGER_LENGTH_M = PROXIMAL_LENGTH_M + DISTAL_LENGTH_M
"""From a finger's proximal joint to its tip, the finger straight (open)."""


def _palm_points() -> FloatArray:
    angles = np.linspace(0.0, 2.0 * math.pi, PALM_RIM_POINTS, endpoint=False)
    circle = np.column_stack([np.cos(angles), np.sin(angles)]) * PALM_RADIUS_M
    front = np.column_stack([circle, np.full(PALM_RIM_POINTS, -GRIP_FRAME_OFFSET_M)])
    back = np.column_stack(
        [circle, np.full(PALM_RIM_POINTS, -(GRIP_FRAME_OFFSET_M + PALM_DEPTH_M))]
    )
    return np.concatenate([front, back])


PALM_POINTS_F_GRIP = _palm_points()
"""(2 * PALM_RIM_POINTS, 3): the front rim, then the back rim, in F_grip (m)."""


def finger_base_points(spread_rad: ArrayLike) -> FloatArray:
    """Proximal joint points of fingers 1, 2, 3 in F_grip, `(N, 3, 3)` for `N` spreads.

    The vectorised form of `grasp.gripper.finger_bases` (same formula, same order).
    """
    theta = np.asarray(spread_rad, dtype=np.float64).reshape(-1)
    n = theta.shape[0]
    out = np.empty((n, 3, 3))
    for finger, side in ((0, 1.0), (1, -1.0)):
        angle = side * theta
        out[:, finger, 0] = KNUCKLE_LENGTH_M * np.cos(angle)
        out[:, finger, 1] = side * SPREAD_AXIS_OFFSET_M + KNUCKLE_LENGTH_M * np.sin(angle)
    out[:, 2, 0] = -KNUCKLE_LENGTH_M
    out[:, 2, 1] = 0.0
    out[:, :, 2] = -GRIP_FRAME_OFFSET_M
    return out


def hand_points(spread_rad: ArrayLike) -> FloatArray:
    """The open hand's test points in F_grip, `(N, P, 3)` for `N` spreads (module docstring):
    palm front rim, palm back rim, finger bases 1-3, fingertips 1-3."""
    bases = finger_base_points(spread_rad)
    tips = bases + np.array([0.0, 0.0, OPEN_FINGER_LENGTH_M])
    palm = np.broadcast_to(PALM_POINTS_F_GRIP, (bases.shape[0], *PALM_POINTS_F_GRIP.shape))
    return np.concatenate([palm, bases, tips], axis=1)


def hand_points_in_object(
    grasps: ArrayLike, back_off_m: float = 0.0
) -> FloatArray:
    """The test points of `(N, 8)` grasps in F_obj, `(N, P, 3)`; with `back_off_m`, the hand
    moved back that far along its approach axis (the pre-grasp pose for
    PRE_GRASP_DISTANCE_M)."""
    arr = _grasp_array(grasps)
    rotation = quat.to_matrix(arr[:, 3:7])
    points = np.einsum("nij,npj->npi", rotation, hand_points(arr[:, 7]))
    origin = arr[:, :3] - back_off_m * rotation[:, :, 2]
    return points + origin[:, None, :]


def table_clearance_m(
    grasps: ArrayLike,
    planes: ArrayLike,
    pre_grasp_distance_m: float = PRE_GRASP_DISTANCE_M,
) -> FloatArray:
    """Height (m) of the lowest hand point above the table, over the grasp pose and the
    pre-grasp pose, for each of `(N, 8)` grasps; negative means through the table.

    `planes` is one `[a, b, c, d]` for all grasps or `(N, 4)`, each with a unit normal
    (`grasp.plane.normalize_plane(s)`); the quaternions must be unit (`validate_grasp_array`).
    The palm rims are taken whole: the lowest point of a circle of radius r whose plane has
    the in-plane normal components (m_x, m_y) lies r * hypot(m_x, m_y) below its centre, so
    the result is exact for the cylinder, not for `PALM_RIM_POINTS` samples of it.
    """
    arr = _grasp_array(grasps)
    table = np.asarray(planes, dtype=np.float64)
    if table.ndim == 1:
        table = np.broadcast_to(table, (arr.shape[0], 4))
    if table.shape != (arr.shape[0], 4):
        raise ValueError(f"planes must be (4,) or ({arr.shape[0]}, 4), got {table.shape}")
    # The table normal in F_grip: m_j = (column j of the rotation) . n. A point p of F_grip
    # is then m . p + (n . position + d) above the table.
    normal = table[:, :3]
    m = np.einsum("nji,nj->ni", _rotation(arr[:, 3:7]), normal)
    base_height = np.einsum("ni,ni->n", arr[:, :3], normal) + table[:, 3]
    rim_dip = PALM_RADIUS_M * np.hypot(m[:, 0], m[:, 1])
    palm_front = -GRIP_FRAME_OFFSET_M * m[:, 2]
    palm_back = -(GRIP_FRAME_OFFSET_M + PALM_DEPTH_M) * m[:, 2]
    bases = finger_base_points(arr[:, 7])
    base_heights = np.einsum("nfi,ni->nf", bases, m)
    tip_heights = base_heights + OPEN_FINGER_LENGTH_M * m[:, 2:3]
    lowest = np.minimum.reduce(
        [
            np.minimum(palm_front, palm_back) - rim_dip,
            base_heights.min(axis=1),
            tip_heights.min(axis=1),
        ]
    ) + base_height
    # Backing off along the approach axis (+z of F_grip, whose height rate is m_z) lowers
    # every point by the same amount.
    return np.minimum(lowest, lowest - pre_grasp_distance_m * m[:, 2])


def clears_table(
    grasps: ArrayLike,
    planes: ArrayLike,
    margin_m: float = 0.0,
    pre_grasp_distance_m: float = PRE_GRASP_DISTANCE_M,
) -> NDArray[np.bool_]:
    """Which of `(N, 8)` grasps keep every hand point more than `margin_m` above the table
    at the grasp pose and at the pre-grasp pose."""
    return table_clearance_m(grasps, planes, pre_grasp_distance_m) > margin_m


def _rotation(quaternions: FloatArray) -> FloatArray:
    """Rotation matrices `(N, 3, 3)` of unit quaternions `[qx, qy, qz, qw]`; the explicit
    form of `grasp.quaternion.to_matrix` without its normalisation and checks (the
    sampler's hot path calls this on every request)."""
    x, y, z, w = quaternions.T
    out = np.empty((quaternions.shape[0], 3, 3))
    out[:, 0, 0] = 1.0 - 2.0 * (y * y + z * z)
    out[:, 0, 1] = 2.0 * (x * y - z * w)
    out[:, 0, 2] = 2.0 * (x * z + y * w)
    out[:, 1, 0] = 2.0 * (x * y + z * w)
    out[:, 1, 1] = 1.0 - 2.0 * (x * x + z * z)
    out[:, 1, 2] = 2.0 * (y * z - x * w)
    out[:, 2, 0] = 2.0 * (x * z - y * w)
    out[:, 2, 1] = 2.0 * (y * z + x * w)
    out[:, 2, 2] = 1.0 - 2.0 * (x * x + y * y)
    return out


def _grasp_array(grasps: ArrayLike) -> FloatArray:
    arr = np.asarray(grasps, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != 8:
        raise ValueError(f"grasps must be (N, 8) [x y z qx qy qz qw theta], got {arr.shape}")
    return arr
