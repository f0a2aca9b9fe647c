"""Property tests for the shared math: table planes, quaternions and the grasp vector."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from grasp import quaternion as quat
from grasp.plane import (
    PlaneError,
    normalize_plane,
    plane_from_pose,
    planes_close,
    pose_from_plane,
    signed_distance,
)
from grasp.vector import Grasp, GraspError

settings.register_profile("grasp", max_examples=60, deadline=None)
settings.load_profile("grasp")

finite = st.floats(-1.0, 1.0, allow_nan=False, allow_infinity=False)
vectors = arrays(np.float64, 3, elements=finite).filter(lambda v: np.linalg.norm(v) > 1e-3)
quaternions = arrays(np.float64, 4, elements=finite).filter(lambda q: np.linalg.norm(q) > 1e-3)
unit_quaternions = quaternions.map(quat.normalize)
offsets_m = st.floats(-0.5, 0.5, allow_nan=False)
angles_rad = st.floats(-math.pi, math.pi, allow_nan=False)
points = arrays(np.float64, (5, 3), elements=st.floats(-0.3, 0.3, allow_nan=False))


@st.composite
def planes(draw: st.DrawFn) -> np.ndarray:
    normal = draw(vectors)
    return normalize_plane(np.concatenate([normal, [draw(offsets_m)]]))


@st.composite
def poses(draw: st.DrawFn) -> np.ndarray:
    out = np.eye(4)
    out[:3, :3] = quat.to_matrix(draw(unit_quaternions))
    out[:3, 3] = draw(arrays(np.float64, 3, elements=st.floats(-0.5, 0.5, allow_nan=False)))
    return out


# ---------------------------------------------------------------------------------- planes


@given(planes(), angles_rad)
def test_plane_to_pose_to_plane_round_trip(plane: np.ndarray, yaw: float) -> None:
    # Normals within ~1.4e-6 rad of -z come back as exactly -z (see from_two_vectors).
    assert np.allclose(plane_from_pose(pose_from_plane(plane, yaw)), plane, atol=2e-6)


@given(poses(), points)
def test_plane_of_a_pose_gives_each_points_height_above_the_table(
    pose: np.ndarray, pts: np.ndarray
) -> None:
    world_z = (pts @ pose[:3, :3].T + pose[:3, 3])[:, 2]
    assert np.allclose(signed_distance(plane_from_pose(pose), pts), world_z, atol=1e-9)


@given(poses(), points, angles_rad)
def test_any_pose_rebuilt_from_its_plane_keeps_every_height(
    pose: np.ndarray, pts: np.ndarray, yaw: float
) -> None:
    rebuilt = pose_from_plane(plane_from_pose(pose), yaw)
    before = (pts @ pose[:3, :3].T + pose[:3, 3])[:, 2]
    after = (pts @ rebuilt[:3, :3].T + rebuilt[:3, 3])[:, 2]
    # from_two_vectors takes normals within ~1.4e-6 rad of -z as exactly opposite: at most
    # 0.3 micrometre at 0.25 m, far below any contact tolerance.
    assert np.allclose(before, after, atol=1e-6)


@given(planes(), points, st.floats(0.01, 100.0))
def test_signed_distance_ignores_the_plane_scale(
    plane: np.ndarray, pts: np.ndarray, k: float
) -> None:
    assert np.allclose(
        signed_distance(normalize_plane(plane * k), pts), signed_distance(plane, pts), atol=1e-9
    )


@given(planes(), points, vectors, offsets_m)
def test_signed_distance_moves_only_with_the_normal_component(
    plane: np.ndarray, pts: np.ndarray, direction: np.ndarray, step: float
) -> None:
    normal = plane[:3]
    along = direction - (direction @ normal) * normal  # in the table's plane
    base = signed_distance(plane, pts)
    assert np.allclose(signed_distance(plane, pts + along), base, atol=1e-9)
    assert np.allclose(signed_distance(plane, pts + step * normal), base + step, atol=1e-9)


@given(planes(), offsets_m)
def test_planes_close_tells_offsets_apart(plane: np.ndarray, shift: float) -> None:
    assume(abs(abs(shift) - 0.002) > 1e-9)  # exactly at the tolerance is round-off's call
    moved = plane + np.array([0.0, 0.0, 0.0, shift])
    assert planes_close(plane, moved) == (abs(shift) < 0.002)


@pytest.mark.parametrize(
    ("plane", "message"),
    [
        ([0.0, 0.0, 0.0, 1.0], "zero"),
        ([0.0, float("nan"), 1.0, 0.0], "NaN"),
        ([0.0, 0.0, 1.0], "4 numbers"),
        ([1e-5, 0.0, 0.0, 1e308], "too large"),
    ],
)
def test_unusable_planes_are_refused(plane: list[float], message: str) -> None:
    with pytest.raises(PlaneError, match=message):
        normalize_plane(plane)


def test_a_huge_normal_is_scaled_not_overflowed() -> None:
    # Found by schemathesis: a normal of 1e308 overflowed the norm to inf, the plane became
    # all zeros and a later check raised outside the request's validation (a 500).
    np.testing.assert_allclose(normalize_plane([1e308, 1e308, 0.0, 0.0]),
                               [2**-0.5, 2**-0.5, 0.0, 0.0])  # fmt: skip
    # Nearer the float limit the norm itself (1.41 x 1.7e308) overflowed: found by a longer
    # schemathesis run after the fix above, the same 500.
    np.testing.assert_allclose(normalize_plane([1.7e308, 1.7e308, 0.0, 0.0]),
                               [2**-0.5, 2**-0.5, 0.0, 0.0])  # fmt: skip
    np.testing.assert_allclose(normalize_plane([1.7e308] * 4), [3**-0.5] * 4)
    np.testing.assert_allclose(normalize_plane([-1.7e308, 0.0, 1.7e308, -1.0]),
                               [-(2**-0.5), 0.0, 2**-0.5, 0.0], atol=1e-300)  # fmt: skip
    np.testing.assert_allclose(normalize_plane([0.0, 0.0, -2.0, 0.03]), [0.0, 0.0, -1.0, 0.015])


# ----------------------------------------------------------------------------- quaternions


@given(unit_quaternions)
def test_matrix_round_trip_is_the_canonical_quaternion(q: np.ndarray) -> None:
    m = quat.to_matrix(q)
    assert np.allclose(m @ m.T, np.eye(3), atol=1e-9)
    assert np.linalg.det(m) == pytest.approx(1.0)
    back = quat.from_matrix(m)
    assert back[3] >= 0.0
    assert quat.angle_between(back, q) == pytest.approx(0.0, abs=1e-6)
    if abs(q[3]) > 1e-6:  # at qw = 0, q and -q are both "canonical" (qw >= 0)
        assert np.allclose(back, quat.canonical(q), atol=1e-7)


@given(quaternions)
def test_canonical_sign_is_the_same_rotation_with_qw_non_negative(q: np.ndarray) -> None:
    c = quat.canonical(q)
    assert c[3] >= 0.0
    assert np.allclose(quat.to_matrix(c), quat.to_matrix(q), atol=1e-9)
    assert np.allclose(quat.canonical(-q), c) or q[3] == 0.0


@given(unit_quaternions, unit_quaternions)
def test_angle_between_is_symmetric_and_sign_blind(a: np.ndarray, b: np.ndarray) -> None:
    assert quat.angle_between(a, b) == pytest.approx(quat.angle_between(b, a), abs=1e-9)
    assert quat.angle_between(a, -a) == pytest.approx(0.0, abs=1e-6)
    assert quat.angle_between(a, -b) == pytest.approx(quat.angle_between(a, b), abs=1e-9)
    assert 0.0 <= quat.angle_between(a, b) <= math.pi + 1e-12


@given(unit_quaternions, vectors, st.floats(0.0, math.pi))
def test_angle_between_measures_an_added_rotation(
    q: np.ndarray, axis: np.ndarray, angle: float
) -> None:
    turned = quat.multiply(q, quat.from_axis_angle(axis, angle))
    assert quat.angle_between(q, turned) == pytest.approx(angle, abs=1e-6)


@given(unit_quaternions, arrays(np.float64, (4, 3), elements=finite))
def test_rotate_preserves_norms_and_matches_the_matrix(q: np.ndarray, v: np.ndarray) -> None:
    out = quat.rotate(q, v)
    assert np.allclose(np.linalg.norm(out, axis=1), np.linalg.norm(v, axis=1), atol=1e-9)
    assert np.allclose(out, v @ quat.to_matrix(q).T, atol=1e-9)


@given(unit_quaternions, unit_quaternions)
def test_product_composes_like_matrices(a: np.ndarray, b: np.ndarray) -> None:
    assert np.allclose(
        quat.to_matrix(quat.multiply(a, b)), quat.to_matrix(a) @ quat.to_matrix(b), atol=1e-9
    )


@given(vectors, vectors)
def test_from_two_vectors_turns_the_first_onto_the_second(a: np.ndarray, b: np.ndarray) -> None:
    q = quat.from_two_vectors(a, b)
    # Directions within ~1.4e-6 rad of opposite are turned onto exactly -a.
    assert np.allclose(quat.rotate(q, a / np.linalg.norm(a)), b / np.linalg.norm(b), atol=2e-6)


@given(vectors)
def test_from_two_vectors_handles_opposite_directions(a: np.ndarray) -> None:
    q = quat.from_two_vectors(a, -a)
    assert np.allclose(quat.rotate(q, a), -a, atol=1e-7)


@given(st.integers(0, 2**32 - 1))
def test_random_quaternions_are_unit_and_canonical(seed: int) -> None:
    q = quat.random_uniform(np.random.default_rng(seed), 16)
    assert np.allclose(np.linalg.norm(q, axis=1), 1.0)
    assert np.all(q[:, 3] >= 0.0)


@given(unit_quaternions)
def test_mujoco_order_round_trip(q: np.ndarray) -> None:
    wxyz = quat.to_wxyz(q)
    assert wxyz[0] == q[3]
    assert np.array_equal(quat.from_wxyz(wxyz), q)


# ------------------------------------------------------------------------------ the grasp

positions = arrays(np.float64, 3, elements=st.floats(-0.3, 0.3, allow_nan=False))
spreads = st.floats(0.0, math.pi / 2, allow_nan=False)


@given(positions, unit_quaternions, spreads)
def test_grasp_text_round_trip(position: np.ndarray, q: np.ndarray, spread: float) -> None:
    grasp = Grasp.from_pose(position, q, spread)
    exact = ",".join(repr(float(v)) for v in grasp.as_vector())
    # Parsing renormalises the quaternion again, which may move its last bit.
    assert np.allclose(Grasp.parse(exact).as_vector(), grasp.as_vector(), rtol=0, atol=1e-15)
    printed = Grasp.parse(str(grasp))  # 6 significant digits
    assert np.allclose(printed.as_vector(), grasp.as_vector(), atol=1e-5)
    assert grasp.quaternion[3] >= 0.0
    assert np.allclose(quat.to_matrix(grasp.quaternion), quat.to_matrix(q), atol=1e-9)


@given(positions, unit_quaternions, spreads)
def test_grasp_accepts_spaces_and_keeps_the_pre_grasp_behind_the_approach(
    position: np.ndarray, q: np.ndarray, spread: float
) -> None:
    text = ", ".join(repr(float(v)) for v in [*position, *q, spread])
    grasp = Grasp.parse(text)
    back = grasp.pre_grasp_position(0.08)
    assert np.allclose(np.asarray(grasp.position) - back, 0.08 * grasp.approach, atol=1e-12)


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("0,0,0,0,0,0,1", "8 comma-separated numbers"),
        ("0,0,0,0,0,0,1,0,0", "8 comma-separated numbers"),
        ("0,0,zero,0,0,0,1,0", "z is not a number"),
        ("0,0,0,0,0,0,1,", "theta is not a number"),
        ("nan,0,0,0,0,0,1,0", "x is not a finite number"),
        ("0,0,0,0,0,inf,1,0", "qz is not a finite number"),
        ("0,0,0,0,0,0,2,0", "quaternion is not unit"),
        ("0,0,0,0,0,0,0,0", "quaternion is not unit"),
        # The value as sent (rad) and in degrees, the range in degrees (design.md section 3).
        ("0,0,0,0,0,0,1,1.6", "theta 1.6 rad \\(91.7 deg\\) is outside \\[0, 90\\] deg"),
        ("0,0,0,0,0,0,1,-0.01", "theta -0.01 rad \\(-0.6 deg\\) is outside \\[0, 90\\] deg"),
        ("11,0,0,0,0,0,1,0", "x is beyond"),
    ],
)
def test_malformed_grasps_name_the_problem(text: str, message: str) -> None:
    with pytest.raises(GraspError, match=message):
        Grasp.parse(text)


@given(st.floats(-1e-7, 1e-7), st.floats(math.pi / 2 - 1e-7, math.pi / 2 + 1e-7))
def test_spread_rounding_at_the_limits_is_clamped(low: float, high: float) -> None:
    for theta, limit in ((low, 0.0), (high, math.pi / 2)):
        grasp = Grasp.parse(f"0,0,0,0,0,0,1,{theta!r}")
        assert grasp.spread == pytest.approx(limit, abs=1e-6)
        assert 0.0 <= grasp.spread <= math.pi / 2
