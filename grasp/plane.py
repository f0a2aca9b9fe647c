"""Table planes in the object frame (design.md section 3).

A plane is `[a, b, c, d]`: `(a, b, c)` the unit normal pointing from the table into the
half-space that holds the object, and `a*x + b*y + c*z + d = 0` on the table's surface.
The simulator's table top is world z = 0 with the object above it.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from grasp import quaternion as quat

FloatArray = NDArray[np.float64]

NORMAL_TOLERANCE = 1e-3
"""A normal whose norm differs from 1 by more than this is rescaled (with d) to unit."""


class PlaneError(ValueError):
    """A table plane that cannot be used: wrong shape, non-finite, or a zero normal."""


def normalize_plane(plane: ArrayLike) -> FloatArray:
    """Validate `[a, b, c, d]` and return it with a unit normal.

    A normal that is unit within `NORMAL_TOLERANCE` is still rescaled exactly; the whole
    4-vector is divided by the normal's norm so that the plane itself does not move.
    """
    arr = np.asarray(plane, dtype=np.float64)
    if arr.shape != (4,):
        raise PlaneError(f"table plane must have 4 numbers [a, b, c, d], got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise PlaneError("table plane has a NaN or infinite value")
    return normalize_planes(arr[None, :])[0]


def normalize_planes(planes: ArrayLike) -> FloatArray:
    """Batch version of `normalize_plane` for `(N, 4)`."""
    arr = np.asarray(planes, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != 4:
        raise PlaneError(f"table planes must be (N, 4), got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise PlaneError("table plane has a NaN or infinite value")
    out, norm = unit_planes(arr)
    if np.any(norm < 1e-9):
        raise PlaneError("table plane normal (a, b, c) is zero")
    if not np.all(np.isfinite(out)):
        raise PlaneError("table plane offset d is too large for its normal (|d| / |n| overflows)")
    return np.asarray(out, dtype=np.float64)


def unit_planes(planes: FloatArray) -> tuple[FloatArray, FloatArray]:
    """`(N, 4)` finite planes divided by their normals' norms, and those norms `(N,)`, with
    no checks (a zero normal leaves its row as it is; an offset too large for its normal
    gives an infinite row).

    The normal is first divided by its largest component: that scaled normal's norm lies in
    [1, sqrt 3], so neither it nor the unit normal can overflow, even where the normal's own
    norm (up to sqrt 3 x 1.8e308, returned as inf) is not a float."""
    with np.errstate(over="ignore", invalid="ignore"):
        scale = np.max(np.abs(planes[:, :3]), axis=1, keepdims=True)
        scaled = planes / np.where(scale > 0.0, scale, 1.0)
        scaled_norm = np.linalg.norm(scaled[:, :3], axis=1, keepdims=True)
        unit = scaled / np.where(scaled_norm > 0.0, scaled_norm, 1.0)
        norm = (scaled_norm * scale)[:, 0]
    return unit, norm


def signed_distance(plane: ArrayLike, points: ArrayLike) -> FloatArray:
    """Height of point(s) above the table (positive on the object's side), metres."""
    p = np.asarray(plane, dtype=np.float64)
    pts = np.asarray(points, dtype=np.float64)
    return pts @ p[:3] + p[3]


def plane_from_pose(world_from_obj: ArrayLike) -> FloatArray:
    """The table plane (world z = 0) expressed in `F_obj`, for an object at this pose.

    With `p_world = R p_obj + t`, the table `e_z . p_world = 0` reads
    `(R^T e_z) . p_obj + t_z = 0`.
    """
    t = np.asarray(world_from_obj, dtype=np.float64)
    rotation, translation = t[:3, :3], t[:3, 3]
    normal = rotation.T @ np.array([0.0, 0.0, 1.0])
    return normalize_plane(np.concatenate([normal, [translation[2]]]))


def pose_from_plane(plane: ArrayLike, yaw_rad: float = 0.0) -> FloatArray:
    """A world-from-object transform that rests the object frame on the table `plane`.

    The plane fixes the object's tilt and height; rotation about the vertical (`yaw_rad`)
    and the x-y position are free (the origin is put above the world origin).
    """
    p = normalize_plane(plane)
    tilt = quat.from_two_vectors(p[:3], [0.0, 0.0, 1.0])
    spin = quat.from_axis_angle([0.0, 0.0, 1.0], yaw_rad)
    q = quat.multiply(spin, tilt)
    out = np.eye(4)
    out[:3, :3] = quat.to_matrix(q)
    out[2, 3] = p[3]
    return out


def planes_close(
    a: ArrayLike, b: ArrayLike, normal_tol_rad: float = 0.02, d_tol_m: float = 0.002
) -> bool:
    """Whether two planes describe the same table within an angle and an offset tolerance."""
    pa, pb = normalize_plane(a), normalize_plane(b)
    angle = float(np.arccos(np.clip(np.dot(pa[:3], pb[:3]), -1.0, 1.0)))
    return angle <= normal_tol_rad and abs(pa[3] - pb[3]) <= d_tol_m


def closest_plane(planes: ArrayLike, plane: ArrayLike) -> int:
    """Index of the plane among `planes` (K, 4) that is closest to `plane`: the smallest angle
    between the normals, ties (within 1e-9 rad) broken by the nearest offset `d`.

    Used to run a grasp given only a free table plane in the nearest stable pose."""
    candidates = normalize_planes(np.atleast_2d(np.asarray(planes, dtype=np.float64)))
    target = normalize_plane(plane)
    angles = np.arccos(np.clip(candidates[:, :3] @ target[:3], -1.0, 1.0))
    offsets = np.abs(candidates[:, 3] - target[3])
    order = np.lexsort((offsets, np.round(angles, 9)))
    return int(order[0])
