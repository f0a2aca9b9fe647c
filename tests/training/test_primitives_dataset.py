"""Loading, validating, hashing and normalising primitive CSVs."""

from __future__ import annotations

import math
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from training.dataset import (
    PLANE_STD_FLOOR,
    DatasetError,
    Normalizer,
    load_primitives,
    split_indices,
    write_primitives,
)

Rows = list[list[object]]


def _csv(tmp_path: Path, rows: Rows, name: str = "p.csv") -> Path:
    header = "x,y,z,qx,qy,qz,qw,theta,a,b,c,d,stable_pose,grasp_type"
    body = [",".join(str(v) for v in row) for row in rows]
    path = tmp_path / name
    path.write_text("\n".join([header, *body]) + "\n")
    return path


def test_valid_file_loads_canonical(tmp_path: Path, rows_factory: Callable[..., Rows]) -> None:
    rows = rows_factory(150)
    flipped = [list(r) for r in rows]
    for r in flipped[::3]:  # write a third of the quaternions with the other sign
        r[3:7] = [-float(v) for v in r[3:7]]  # type: ignore[arg-type]
    prims = load_primitives(_csv(tmp_path, flipped))
    assert len(prims) == 150
    assert np.all(prims.grasps[:, 6] >= 0.0)
    assert np.allclose(np.linalg.norm(prims.grasps[:, 3:7], axis=1), 1.0)
    assert set(prims.stable_poses.tolist()) == {0, 1, 2}
    assert set(prims.grasp_types) == {"top", "side"}
    # The sign flip is the same rotation, so the canonical data and its hash are unchanged.
    assert prims.sha256 == load_primitives(_csv(tmp_path, rows, "q.csv")).sha256


def test_hash_ignores_order_and_formatting_but_not_values(
    tmp_path: Path, rows_factory: Callable[..., Rows]
) -> None:
    rows = rows_factory(40)
    base = load_primitives(_csv(tmp_path, rows)).sha256
    reordered = load_primitives(_csv(tmp_path, rows[::-1], "r.csv")).sha256
    assert reordered == base
    reformatted = [[f"{v:.12f}" if isinstance(v, float) else v for v in r] for r in rows]
    assert load_primitives(_csv(tmp_path, reformatted, "f.csv")).sha256 == base
    moved = [list(r) for r in rows]
    moved[5][0] = float(moved[5][0]) + 0.001  # type: ignore[arg-type]
    assert load_primitives(_csv(tmp_path, moved, "m.csv")).sha256 != base


def test_round_trip_through_write(tmp_path: Path, primitives_csv: Path) -> None:
    prims = load_primitives(primitives_csv)
    out = tmp_path / "again.csv"
    write_primitives(out, prims)
    again = load_primitives(out)
    assert np.allclose(again.grasps, prims.grasps, rtol=0.0, atol=1e-12)
    assert again.sha256 == prims.sha256


def test_too_few_rows_names_them(tmp_path: Path, rows_factory: Callable[..., Rows]) -> None:
    with pytest.raises(DatasetError) as info:
        load_primitives(_csv(tmp_path, rows_factory(19)))
    assert "19 primitives" in str(info.value)
    assert "lines 2-20" in str(info.value)
    assert info.value.lines == tuple(range(2, 21))


def _broken(rows: Rows, line: int, column: int, value: object) -> Rows:
    out = [list(r) for r in rows]
    out[line - 2][column] = value
    return out


@pytest.mark.parametrize(
    ("column", "value", "words"),
    [
        (1, "nan", "y not finite"),
        (3, 0.9, "quaternion not unit"),
        (7, 2.0, "theta 2.0000 rad (114.6 deg) outside [0, 90] deg"),
        (7, -0.1, "theta -0.1000 rad (-5.7 deg) outside [0, 90] deg"),
        (0, "abc", "x is not a number"),
        (12, "first", "stable_pose is not an integer"),
    ],
)
def test_bad_value_names_its_line(
    tmp_path: Path, rows_factory: Callable[..., Rows], column: int, value: object, words: str
) -> None:
    rows = _broken(rows_factory(40), 7, column, value)
    with pytest.raises(DatasetError) as info:
        load_primitives(_csv(tmp_path, rows))
    message = str(info.value)
    assert f"line 7: {words}" in message
    assert info.value.lines == (7,)
    assert "\n" not in message


def test_every_bad_row_is_listed(tmp_path: Path, rows_factory: Callable[..., Rows]) -> None:
    rows = _broken(rows_factory(40), 4, 3, 0.5)
    rows = _broken(rows, 11, 3, 2.0)
    rows = _broken(rows, 30, 7, 3.0)
    with pytest.raises(DatasetError) as info:
        load_primitives(_csv(tmp_path, rows))
    assert info.value.lines == (4, 11, 30)
    assert "3 bad rows" in str(info.value)


def test_zero_plane_normal(tmp_path: Path, rows_factory: Callable[..., Rows]) -> None:
    rows = [list(r) for r in rows_factory(40)]
    rows[8][8:11] = [0.0, 0.0, 0.0]
    with pytest.raises(DatasetError, match=r"line 10: table plane normal \(a, b, c\) is zero"):
        load_primitives(_csv(tmp_path, rows))


def test_plane_normals_near_the_float_limit_are_scaled_not_zeroed(
    tmp_path: Path, rows_factory: Callable[..., Rows]
) -> None:
    # The norm of (1.7e308, 1.7e308, 0) is no float: dividing by it made the plane zeros.
    rows = [list(r) for r in rows_factory(40)]
    for row in rows:
        row[8:12] = [1.7e308, 1.7e308, 0.0, 0.0]
    data = load_primitives(_csv(tmp_path, rows))
    np.testing.assert_allclose(data.planes, [[2**-0.5, 2**-0.5, 0.0, 0.0]] * 40)


def test_an_offset_too_large_for_its_normal_names_its_line(
    tmp_path: Path, rows_factory: Callable[..., Rows]
) -> None:
    rows = [list(r) for r in rows_factory(40)]
    rows[8][8:12] = [1e-5, 0.0, 0.0, 1e308]
    with pytest.raises(DatasetError, match=r"line 10: table plane offset d is too large"):
        load_primitives(_csv(tmp_path, rows))


def test_plane_inconsistent_with_its_stable_pose(
    tmp_path: Path, rows_factory: Callable[..., Rows]
) -> None:
    rows = [list(r) for r in rows_factory(40)]
    # Row index 6 is stable pose 0 like row 0 (line 2); move its table 5 cm.
    assert rows[6][12] == rows[0][12] == 0
    rows[6][11] = float(rows[6][11]) + 0.05  # type: ignore[arg-type]
    with pytest.raises(DatasetError) as info:
        load_primitives(_csv(tmp_path, rows))
    assert "line 8: table plane differs from stable pose 0's plane on line 2" in str(info.value)


def test_non_unit_plane_normal_is_rescaled(
    tmp_path: Path, rows_factory: Callable[..., Rows]
) -> None:
    rows = [list(r) for r in rows_factory(40)]
    for r in rows:
        r[8:12] = [2.0 * float(v) for v in r[8:12]]  # type: ignore[arg-type]
    prims = load_primitives(_csv(tmp_path, rows))
    assert np.allclose(np.linalg.norm(prims.planes[:, :3], axis=1), 1.0)


def test_wrong_header_and_field_count(tmp_path: Path, rows_factory: Callable[..., Rows]) -> None:
    path = tmp_path / "h.csv"
    path.write_text("x,y,z,qw,qx,qy,qz,theta,a,b,c,d,stable_pose,grasp_type\n1,2\n")
    with pytest.raises(DatasetError, match="line 1: header must be x,y,z,qx,qy,qz,qw"):
        load_primitives(path)
    rows = [list(r) for r in rows_factory(40)]
    rows[2] = rows[2][:10]
    with pytest.raises(DatasetError, match="line 4: 10 fields, expected 14"):
        load_primitives(_csv(tmp_path, rows))
    with pytest.raises(DatasetError, match="cannot read"):
        load_primitives(tmp_path / "missing.csv")


def test_normalizer_keeps_targets_off_the_sigmoid_asymptotes(primitives_csv: Path) -> None:
    prims = load_primitives(primitives_csv)
    norm = Normalizer.fit(prims)
    model = norm.grasps_to_model(prims.grasps)
    assert model[:, :3].min() > 0.05 and model[:, :3].max() < 0.95
    assert model[:, 7].min() == 0.0 and model[:, 7].max() == pytest.approx(1.0)
    back = norm.grasps_from_model(model)
    assert np.allclose(back, prims.grasps, atol=1e-12)
    # Every table normal here is axis-aligned, each component takes few values: the floor holds
    # and the standardised planes stay bounded.
    planes = norm.planes_to_model(prims.planes)
    assert np.all(np.asarray(norm.plane_std) >= PLANE_STD_FLOOR)
    assert np.abs(planes).max() < 10.0
    assert Normalizer.from_json(norm.to_json()) == norm


def test_normalizer_floors_a_constant_axis(
    tmp_path: Path, rows_factory: Callable[..., Rows]
) -> None:
    rows = [list(r) for r in rows_factory(30)]
    for r in rows:
        r[2] = 0.02  # every grasp at the same height
    norm = Normalizer.fit(load_primitives(_csv(tmp_path, rows)))
    span = norm.position_high[2] - norm.position_low[2]
    assert span == pytest.approx(0.01 * 1.2)


def test_split_keeps_every_group_in_training(primitives_csv: Path) -> None:
    prims = load_primitives(primitives_csv)
    train, val = split_indices(prims, 0.15, seed=0)
    assert len(set(train) | set(val)) == len(prims) and not set(train) & set(val)
    assert 0.1 * len(prims) <= len(val) <= 0.2 * len(prims)
    groups_in_train = {(int(prims.stable_poses[i]), prims.grasp_types[i]) for i in train}
    assert groups_in_train == set(prims.groups())
    again = split_indices(prims, 0.15, seed=0)
    assert np.array_equal(again[0], train)
    assert not np.array_equal(split_indices(prims, 0.15, seed=1)[1], val)
    assert math.isclose(len(split_indices(prims, 0.0, seed=0)[0]), len(prims))


def test_half_turns_get_one_sign() -> None:
    from training.dataset import canonical_quaternions

    half_turns = np.array([[1.0, 0.0, 0.0, 0.0], [0.0, -0.6, 0.8, 0.0], [0.6, 0.0, -0.8, -0.0]])
    out = canonical_quaternions(np.concatenate([half_turns, -half_turns]))
    assert np.array_equal(out[:3], out[3:])
    assert np.array_equal(out[1], [0.0, 0.6, -0.8, 0.0])
    ordinary = np.array([[0.1, 0.2, 0.3, -0.9]])
    assert np.array_equal(canonical_quaternions(ordinary), -ordinary)
