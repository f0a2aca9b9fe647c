"""The open fingers' clearances to an object's hulls (`grasp.finger_clearance`)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from grasp.clearance import OPEN_FINGER_LENGTH_M, finger_base_points
from grasp.finger_clearance import (
    CLEARANCE_CAP_M,
    EDGE_SAMPLES_AT,
    MAX_PLANES,
    POINTS_PER_FINGER,
    finger_clearance_m,
    finger_points,
    hull_planes,
)
from grasp.gripper import FINGER_THICKNESS_M, GRIP_FRAME_OFFSET_M, KNUCKLE_LENGTH_M
from grasp.objects import load_asset

IDENTITY = (0.0, 0.0, 0.0, 1.0)


def box(low: tuple[float, float, float], high: tuple[float, float, float]) -> np.ndarray:
    corners = [(x, y, z) for x in (low[0], high[0]) for y in (low[1], high[1])
               for z in (low[2], high[2])]  # fmt: skip
    return np.array(corners, dtype=np.float64)


def grasp_at(position: tuple[float, float, float], spread: float = 0.0) -> np.ndarray:
    return np.array([[*position, *IDENTITY, spread]])


@pytest.mark.parametrize("spread", [0.0, math.pi / 6, math.pi / 4, math.pi / 2])
def test_the_edges_surround_each_finger_centre_line(spread: float) -> None:
    points = finger_points([spread]).reshape(3, len(EDGE_SAMPLES_AT), 4, 3)
    bases = finger_base_points([spread])[0]
    for finger in range(3):
        for k, along in enumerate(EDGE_SAMPLES_AT):
            centre = bases[finger] + np.array([0.0, 0.0, along * OPEN_FINGER_LENGTH_M])
            np.testing.assert_allclose(points[finger, k].mean(axis=0), centre, atol=1e-12)
            # The four edges are the corners of the link's cross-section: 24 x 18 mm.
            spread_of_edges = np.linalg.norm(points[finger, k] - centre, axis=1)
            np.testing.assert_allclose(spread_of_edges, math.hypot(0.012, 0.009), atol=1e-12)


def test_a_wall_beside_the_fixed_finger_is_measured_from_the_finger_s_outer_edge() -> None:
    # Finger 3 stands at x = -K in F_grip, its outer edge FINGER_THICKNESS_M / 2 further out;
    # the other two fingers are at +x. A wall (a slab) to the left of finger 3, from z = -1 to
    # 1 so that the whole finger runs along it.
    outer_edge_x = -KNUCKLE_LENGTH_M - FINGER_THICKNESS_M / 2
    gap = 0.004
    wall = box((-1.0, -1.0, -1.0), (outer_edge_x - gap, 1.0, 1.0))
    planes = hull_planes([wall])
    clearance = finger_clearance_m(grasp_at((0.0, 0.0, 0.0)), planes)[0]
    assert clearance[2] == pytest.approx(gap, abs=1e-9)
    assert clearance[0] == clearance[1] == CLEARANCE_CAP_M  # 10 cm away: capped
    # Move the hand 1 cm towards the wall: the edge is 6 mm inside it.
    inside = finger_clearance_m(grasp_at((-0.01, 0.0, 0.0)), planes)[0]
    assert inside[2] == pytest.approx(gap - 0.01, abs=1e-9)


def test_a_part_below_the_fingertips_is_cleared_only_when_the_fingers_stop_above_it() -> None:
    # A block under the hand: the tips are at z = OPEN_FINGER_LENGTH_M - G in F_grip.
    tip_z = OPEN_FINGER_LENGTH_M - GRIP_FRAME_OFFSET_M
    block = box((-0.2, -0.2, tip_z + 0.002), (0.2, 0.2, tip_z + 0.1))
    planes = hull_planes([block])
    above = finger_clearance_m(grasp_at((0.0, 0.0, 0.0)), planes)[0]
    np.testing.assert_allclose(above, 0.002, atol=1e-9)
    pressed = finger_clearance_m(grasp_at((0.0, 0.0, 0.007)), planes)[0]
    np.testing.assert_allclose(pressed, -0.005, atol=1e-9)


def test_turning_the_hand_turns_its_fingers() -> None:
    # Turned 180 degrees about the approach axis, finger 3 is on the +x side, where a wall
    # stands 4 mm inside the outer edges of fingers 1 and 2 (x = K + T/2 at spread 0).
    wall = box((KNUCKLE_LENGTH_M + FINGER_THICKNESS_M / 2 - 0.004, -1.0, -1.0), (1.0, 1.0, 1.0))
    planes = hull_planes([wall])
    straight = finger_clearance_m(grasp_at((0.0, 0.0, 0.0)), planes)[0]
    turned = finger_clearance_m(np.array([[0.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0]]), planes)[0]
    np.testing.assert_allclose(straight, [-0.004, -0.004, CLEARANCE_CAP_M], atol=1e-9)
    np.testing.assert_allclose(turned, [CLEARANCE_CAP_M, CLEARANCE_CAP_M, -0.004], atol=1e-9)


def test_the_clearance_to_several_hulls_is_to_the_nearest() -> None:
    near = box((0.10, -0.01, -0.01), (0.12, 0.01, 0.2))
    far = box((0.3, -0.01, -0.01), (0.32, 0.01, 0.2))
    one = finger_clearance_m(grasp_at((0.0, 0.0, 0.0)), hull_planes([near]))
    both = finger_clearance_m(grasp_at((0.0, 0.0, 0.0)), hull_planes([far, near]))
    np.testing.assert_array_equal(one, both)


def test_a_box_hull_has_its_six_planes_and_padding_changes_nothing() -> None:
    cube = box((-0.01, -0.01, -0.01), (0.01, 0.01, 0.01))
    planes = hull_planes([cube])
    assert planes.shape == (1, 6, 4)
    np.testing.assert_allclose(np.linalg.norm(planes[0, :, :3], axis=1), 1.0)
    np.testing.assert_allclose(planes[0, :, 3], -0.01)
    padded = hull_planes([cube, box((0.0, 0.0, 0.0), (0.1, 0.1, 0.1)) + 0.2])
    assert padded.shape == (2, 6, 4)


@pytest.mark.parametrize("name", ["bent_pipe", "pulley", "cinder_block"])
def test_the_demo_parts_hulls_are_kept_within_their_budget_and_close_to_the_part(
    name: str,
) -> None:
    obj = load_asset(name)
    planes = hull_planes(obj.hulls)
    assert planes.shape[0] == len(obj.hulls)
    assert planes.shape[0] * planes.shape[1] <= MAX_PLANES
    for hull, own in zip(obj.hulls, planes, strict=True):
        # Simplified hulls lie inside the originals: no original vertex is far outside.
        outside = (np.asarray(hull) @ own[:, :3].T + own[:, 3]).max(axis=1)
        assert outside.max() < 0.004
    assert hull_planes(obj.hulls).tobytes() == planes.tobytes()


def test_bad_grasp_arrays_are_refused() -> None:
    planes = hull_planes([box((0.0, 0.0, 0.0), (0.01, 0.01, 0.01))])
    with pytest.raises(ValueError, match=r"\(N, 8\)"):
        finger_clearance_m(np.zeros((3, 7)), planes)
    with pytest.raises(ValueError, match="at least one"):
        hull_planes([])
    assert POINTS_PER_FINGER == 12
