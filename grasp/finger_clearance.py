"""How close the open fingers come to the object: a signed distance per finger to its hulls.

Most failures of ranked grasps on a blocky part are approach collisions: an open finger
slides down into a wall of the part and pushes it more than the trial allows (design.md
section 6, step 3). The evaluator learns that only from examples unless it is told where
the part is; these are the numbers it is told.

The open fingers stand straight along +z of `F_grip` (`grasp.clearance`). Each link is a box
FINGER_THICKNESS_M thick along the finger's closing direction and FINGER_WIDTH_M wide across
it (`sim_worker.gripper`), from the proximal joint to the tip, OPEN_FINGER_LENGTH_M long. The
test points of a finger are its four edges along its length, each sampled at
EDGE_SAMPLES_AT of the length (the half nearest the palm is left out: a finger that reaches
the part there has already met it with its outer half). The approach is along the fingers,
so what the edges touch at the grasp pose is what they swept through on the way.

A point's distance to one convex hull is bounded from below by the largest of its face
planes' signed distances (exact inside the hull and where the nearest feature is a face);
its distance to the part is the smallest over the hulls. A finger's clearance is the
smallest over its points: negative means an edge is inside the part by that much.

Each point is `A + cos(theta) B + sin(theta) C` in `F_grip` with constant vectors (fingers 1
and 2 turn by +theta and -theta, finger 3 stays), so that the evaluator's graph computes
them with a product of constants (`point_coefficients`).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from grasp import quaternion as quat
from grasp.clearance import OPEN_FINGER_LENGTH_M
from grasp.gripper import (
    FINGER_THICKNESS_M,
    FINGER_WIDTH_M,
    GRIP_FRAME_OFFSET_M,
    KNUCKLE_LENGTH_M,
    SPREAD_AXIS_OFFSET_M,
)

FloatArray = NDArray[np.float64]

EDGE_SAMPLES_AT = (0.5, 0.75, 1.0)
"""Where along an open finger (share of OPEN_FINGER_LENGTH_M from the proximal joint) its
edges are sampled."""

EDGES = ((-1.0, -1.0), (-1.0, 1.0), (1.0, -1.0), (1.0, 1.0))
"""The four long edges of a link: (side along the closing direction, side across it)."""

POINTS_PER_FINGER = len(EDGES) * len(EDGE_SAMPLES_AT)

MAX_PLANES_PER_HULL = 32
"""Face planes kept per hull: a curved hull (a pipe segment, a flange) is replaced by the
hull of a subset of its vertices chosen farthest-first, within a millimetre or two of it on
the demo parts; this bounds the cost, which grows with points x planes."""

MAX_PLANES = 720
"""Face planes kept in all: a part with many hulls gets fewer per hull."""

CLEARANCE_CAP_M = 0.03
"""Clearances are reported up to this: farther than 3 cm a finger cannot touch the part
during the approach, and the lower bound means little there."""

PLANE_DECIMALS = 9
"""Coplanar triangles of a hull give one plane once rounded to this many decimals."""


def point_coefficients() -> tuple[FloatArray, FloatArray, FloatArray]:
    """`(A, B, C)`, each `(3 * POINTS_PER_FINGER, 3)`: the test points in `F_grip` are
    `A + cos(theta) B + sin(theta) C`, finger 1's first, then finger 2's, then finger 3's."""
    half_t, half_w = FINGER_THICKNESS_M / 2, FINGER_WIDTH_M / 2
    a_rows, b_rows, c_rows = [], [], []
    for finger in (1, 2, 3):
        for along in EDGE_SAMPLES_AT:
            z = -GRIP_FRAME_OFFSET_M + along * OPEN_FINGER_LENGTH_M
            for s_close, s_across in EDGES:
                if finger == 3:
                    # Base (-K, 0), closing +x, across +y (z x closing).
                    a_rows.append((-KNUCKLE_LENGTH_M + s_close * half_t, s_across * half_w, z))
                    b_rows.append((0.0, 0.0, 0.0))
                    c_rows.append((0.0, 0.0, 0.0))
                    continue
                side = 1.0 if finger == 1 else -1.0
                # At angle phi = side * theta: base (K cos phi, side Aw + K sin phi), closing
                # (-cos phi, -sin phi), across (sin phi, -cos phi); cos phi = cos theta and
                # sin phi = side sin theta.
                k = KNUCKLE_LENGTH_M - s_close * half_t
                a_rows.append((0.0, side * SPREAD_AXIS_OFFSET_M, z))
                b_rows.append((k, -s_across * half_w, 0.0))
                c_rows.append((s_across * half_w * side, side * k, 0.0))
    return np.array(a_rows), np.array(b_rows), np.array(c_rows)


def finger_points(spread_rad: ArrayLike) -> FloatArray:
    """The test points of `N` spreads in `F_grip`, `(N, 3 * POINTS_PER_FINGER, 3)`."""
    theta = np.asarray(spread_rad, dtype=np.float64).reshape(-1, 1, 1)
    a, b, c = point_coefficients()
    return a + np.cos(theta) * b + np.sin(theta) * c


def _farthest_first(vertices: FloatArray) -> FloatArray:
    """`vertices` reordered farthest-first from the one farthest from their mean: every
    prefix is spread over the whole hull."""
    order = [int(np.argmax(np.linalg.norm(vertices - vertices.mean(0), axis=1)))]
    distance = np.linalg.norm(vertices - vertices[order[0]], axis=1)
    for _ in range(vertices.shape[0] - 1):
        nxt = int(np.argmax(distance))
        order.append(nxt)
        distance = np.minimum(distance, np.linalg.norm(vertices - vertices[nxt], axis=1))
    return vertices[order]


def _unique_planes(vertices: FloatArray) -> FloatArray:
    from scipy.spatial import ConvexHull

    equations = ConvexHull(vertices).equations
    return np.unique(np.round(equations, PLANE_DECIMALS), axis=0)


def _simplified_planes(hull: FloatArray, max_planes: int) -> FloatArray:
    """At most `max_planes` face planes of the hull of a farthest-first prefix of `hull`'s
    vertices, the longest prefix tried that fits; a hull of k vertices has at most 2k - 4
    faces, so `(max_planes + 4) // 2` vertices always fit."""
    vertices = _farthest_first(np.unique(np.asarray(hull, dtype=np.float64), axis=0))
    floor = min(vertices.shape[0], max(4, (max_planes + 4) // 2))
    keep = vertices.shape[0]
    while True:
        planes = _unique_planes(vertices[:keep])
        if planes.shape[0] <= max_planes or keep <= floor:
            return planes[:max_planes]
        keep = max(floor, int(keep * 0.8))


def hull_planes(
    hulls: tuple[FloatArray, ...] | list[FloatArray],
    max_per_hull: int = MAX_PLANES_PER_HULL,
    max_total: int = MAX_PLANES,
) -> FloatArray:
    """The face planes of convex hulls (`ObjectModel.hulls`), `(H, F, 4)` rows `[n, d]`
    with `n . p + d <= 0` inside and `|n| = 1`; every hull padded to `F` planes by
    repeating one of its own (which changes no maximum). Deterministic."""
    if not hulls:
        raise ValueError("an object needs at least one collision hull")
    per_hull = max(4, min(max_per_hull, max_total // len(hulls)))
    planes = [_simplified_planes(hull, per_hull) for hull in hulls]
    width = max(p.shape[0] for p in planes)
    out = np.empty((len(planes), width, 4))
    for i, p in enumerate(planes):
        out[i, : p.shape[0]] = p
        out[i, p.shape[0] :] = p[0]
    return out


def finger_clearance_m(grasps: ArrayLike, planes: FloatArray) -> FloatArray:
    """`(N, 3)` clearances (m) of fingers 1, 2, 3 of `(N, 8)` grasps in `F_obj` to the
    hulls of `planes` (`hull_planes`), capped at CLEARANCE_CAP_M; negative is inside."""
    arr = np.asarray(grasps, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != 8:
        raise ValueError(f"grasps must be (N, 8) [x y z qx qy qz qw theta], got {arr.shape}")
    rotation = quat.to_matrix(arr[:, 3:7])
    points = np.einsum("nij,npj->npi", rotation, finger_points(arr[:, 7])) + arr[:, None, :3]
    h, f, _ = planes.shape
    signed = points @ planes[:, :, :3].reshape(h * f, 3).T + planes[:, :, 3].reshape(-1)
    per_point = signed.reshape(*points.shape[:2], h, f).max(axis=3).min(axis=2)
    per_finger = per_point.reshape(arr.shape[0], 3, POINTS_PER_FINGER).min(axis=2)
    return np.minimum(per_finger, CLEARANCE_CAP_M)
