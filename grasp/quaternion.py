"""Unit quaternions, scalar last (`[qx, qy, qz, qw]`), as everywhere in the project.

All functions take and return numpy arrays and broadcast over a leading batch axis:
a single quaternion is shape `(4,)`, a batch is `(N, 4)`.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]

UNIT_TOLERANCE = 1e-3
"""A quaternion whose norm differs from 1 by more than this is not accepted as unit."""


def as_array(q: ArrayLike) -> FloatArray:
    return np.asarray(q, dtype=np.float64)


def normalize(q: ArrayLike) -> FloatArray:
    """Scale to unit norm. A zero quaternion raises `ValueError`."""
    arr = as_array(q)
    norm = np.linalg.norm(arr, axis=-1, keepdims=True)
    if np.any(norm == 0.0) or not np.all(np.isfinite(norm)):
        raise ValueError("quaternion has zero or non-finite norm")
    return arr / norm


CANONICAL_TIE_EPS = 1e-12
"""Components this close to zero do not decide the sign of a canonical quaternion."""


def canonical(q: ArrayLike) -> FloatArray:
    """The representative with `qw >= 0` (q and -q are the same rotation).

    For half-turns (`qw == 0`) both signs have `qw >= 0`; the tie is broken by the first
    non-zero of `qx`, `qy`, `qz` being positive, so that every rotation has one representative
    (the same rule as `grasp.primitives.canonical_quaternions`, which hashes datasets).
    """
    arr = as_array(q)
    sign = np.ones(arr.shape[:-1] + (1,))
    undecided = np.ones(arr.shape[:-1] + (1,), dtype=bool)
    for axis in (3, 0, 1, 2):
        component = arr[..., axis : axis + 1]
        decisive = undecided & (np.abs(component) > CANONICAL_TIE_EPS)
        sign = np.where(decisive & (component < 0.0), -1.0, sign)
        undecided &= ~decisive
    out = arr * sign
    # A qw within the tie band may have come out as -0 or -1e-300: keep qw >= 0 exact.
    out[..., 3] = np.abs(out[..., 3])
    return out


def multiply(a: ArrayLike, b: ArrayLike) -> FloatArray:
    """Hamilton product `a * b`: rotating by `b` first, then by `a`."""
    qa, qb = as_array(a), as_array(b)
    ax, ay, az, aw = np.moveaxis(qa, -1, 0)
    bx, by, bz, bw = np.moveaxis(qb, -1, 0)
    return np.stack(
        [
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
            aw * bw - ax * bx - ay * by - az * bz,
        ],
        axis=-1,
    )


def conjugate(q: ArrayLike) -> FloatArray:
    arr = as_array(q).copy()
    arr[..., :3] *= -1.0
    return arr


def to_matrix(q: ArrayLike) -> FloatArray:
    """Rotation matrix (..., 3, 3) of unit quaternion(s)."""
    x, y, z, w = np.moveaxis(normalize(q), -1, 0)
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
            np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
            np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
        ],
        axis=-2,
    )


def from_matrix(m: ArrayLike) -> FloatArray:
    """Canonical unit quaternion of a rotation matrix (Shepperd's method, single matrix)."""
    r = as_array(m)
    if r.shape != (3, 3):
        raise ValueError("from_matrix takes one 3x3 matrix")
    trace = np.trace(r)
    if trace > 0.0:
        s = 2.0 * np.sqrt(trace + 1.0)
        q = [(r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s, s / 4]
    elif r[0, 0] > r[1, 1] and r[0, 0] > r[2, 2]:
        s = 2.0 * np.sqrt(1.0 + r[0, 0] - r[1, 1] - r[2, 2])
        q = [s / 4, (r[0, 1] + r[1, 0]) / s, (r[0, 2] + r[2, 0]) / s, (r[2, 1] - r[1, 2]) / s]
    elif r[1, 1] > r[2, 2]:
        s = 2.0 * np.sqrt(1.0 + r[1, 1] - r[0, 0] - r[2, 2])
        q = [(r[0, 1] + r[1, 0]) / s, s / 4, (r[1, 2] + r[2, 1]) / s, (r[0, 2] - r[2, 0]) / s]
    else:
        s = 2.0 * np.sqrt(1.0 + r[2, 2] - r[0, 0] - r[1, 1])
        q = [(r[0, 2] + r[2, 0]) / s, (r[1, 2] + r[2, 1]) / s, s / 4, (r[1, 0] - r[0, 1]) / s]
    return canonical(normalize(q))


def rotate(q: ArrayLike, v: ArrayLike) -> FloatArray:
    """Rotate vector(s) `v` (..., 3) by quaternion(s) `q` (..., 4)."""
    return np.einsum("...ij,...j->...i", to_matrix(q), as_array(v))


def from_axis_angle(axis: ArrayLike, angle_rad: float | ArrayLike) -> FloatArray:
    ax = as_array(axis)
    ax = ax / np.linalg.norm(ax, axis=-1, keepdims=True)
    half = 0.5 * np.asarray(angle_rad, dtype=np.float64)[..., None]
    return np.concatenate([ax * np.sin(half), np.cos(half)], axis=-1)


def angle_between(a: ArrayLike, b: ArrayLike) -> FloatArray:
    """Rotation angle (rad) between orientations: `2 * acos(|<a, b>|)`, sign-invariant."""
    dot = np.abs(np.sum(normalize(a) * normalize(b), axis=-1))
    return 2.0 * np.arccos(np.clip(dot, 0.0, 1.0))


def random_uniform(rng: np.random.Generator, n: int) -> FloatArray:
    """`n` canonical quaternions uniformly distributed over SO(3) (Shoemake)."""
    u1, u2, u3 = rng.random((3, n))
    q = np.stack(
        [
            np.sqrt(1 - u1) * np.sin(2 * np.pi * u2),
            np.sqrt(1 - u1) * np.cos(2 * np.pi * u2),
            np.sqrt(u1) * np.sin(2 * np.pi * u3),
            np.sqrt(u1) * np.cos(2 * np.pi * u3),
        ],
        axis=-1,
    )
    return canonical(q)


def from_two_vectors(a: ArrayLike, b: ArrayLike) -> FloatArray:
    """The smallest rotation taking direction `a` onto direction `b` (single vectors)."""
    u = as_array(a) / np.linalg.norm(a)
    v = as_array(b) / np.linalg.norm(b)
    dot = float(np.dot(u, v))
    if dot < -1.0 + 1e-12:
        # Opposite vectors: rotate by pi about any axis orthogonal to u.
        helper = np.array([1.0, 0.0, 0.0]) if abs(u[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
        axis = np.cross(u, helper)
        return canonical(from_axis_angle(axis, np.pi))
    q = np.concatenate([np.cross(u, v), [1.0 + dot]])
    return canonical(normalize(q))


def to_wxyz(q: ArrayLike) -> FloatArray:
    """MuJoCo order (scalar first) from the project's scalar-last order."""
    return np.roll(as_array(q), 1, axis=-1)


def from_wxyz(q: ArrayLike) -> FloatArray:
    return np.roll(as_array(q), -1, axis=-1)
