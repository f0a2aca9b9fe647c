"""The committed expert primitive sets (`assets/primitives/*.csv`) and their reader/writer."""

from __future__ import annotations

import importlib.util
import math
import os
import subprocess
import sys
from dataclasses import replace
from pathlib import Path
from types import ModuleType

import numpy as np
import pytest

from grasp.gripper import SPREAD_PRIMITIVE_VALUES_RAD
from grasp.objects import PRIMITIVES_DIR, ObjectModel, asset_names, load_asset
from grasp.primitives import (
    PRIMITIVE_COLUMNS,
    PrimitivesError,
    PrimitiveSet,
    read_primitives,
    write_primitives,
)
from grasp.vector import Grasp
from sim_worker.report import sample_rows
from sim_worker.trial import run_trials

ROOT = Path(__file__).resolve().parents[2]
DEMO_OBJECTS = ("bent_pipe", "cinder_block", "pulley")
SAMPLE_ROWS = 8
SUCCESS_FLOOR = 0.95
ROWS_RANGE = (120, 150)
MIN_GRASP_TYPES = 4
MIN_SPREAD_VALUES = 3


def generator() -> ModuleType:
    """`assets/primitives.py`, loaded from its path: it is a script beside the folder
    `assets/primitives/` of the CSVs it writes, which an `import` could mistake for it."""
    name = "assets_primitives_generator"
    if name in sys.modules:
        return sys.modules[name]
    spec = importlib.util.spec_from_file_location(name, ROOT / "assets" / "primitives.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module  # dataclasses look their module up while the class is made
    spec.loader.exec_module(module)
    return module


def committed(name: str) -> tuple[ObjectModel, PrimitiveSet]:
    if name not in asset_names():
        pytest.skip(f"bundled asset {name!r} is not built (run assets/build.py)")
    path = PRIMITIVES_DIR / f"{name}.csv"
    if not path.is_file():
        pytest.fail(f"{path} is missing: run .venv/bin/python assets/primitives.py")
    obj = load_asset(name)
    return obj, read_primitives(path, obj=obj)


@pytest.mark.parametrize("name", DEMO_OBJECTS)
def test_committed_set_meets_the_requirements(name: str) -> None:
    obj, prims = committed(name)
    low, high = ROWS_RANGE
    assert low <= len(prims) <= high
    assert set(prims.stable_poses.tolist()) == {p.index for p in obj.stable_poses}
    assert len(set(prims.grasp_types)) >= MIN_GRASP_TYPES
    used = {
        value for value in SPREAD_PRIMITIVE_VALUES_RAD
        if np.any(np.abs(prims.grasps[:, 7] - value) < 1e-9)
    }  # fmt: skip
    assert len(used) >= MIN_SPREAD_VALUES
    # Spreads are the paper's four values, not something in between.
    nearest = np.min(
        np.abs(prims.grasps[:, 7:8] - np.asarray(SPREAD_PRIMITIVE_VALUES_RAD)), axis=1
    )
    assert np.all(nearest < 1e-9)
    # Several variants per group, not one grasp repeated.
    for members in prims.groups().values():
        assert len({tuple(np.round(prims.grasps[i], 6)) for i in members}) == len(members)


MAX_PENETRATION_M = 0.003
"""A rubber pad gives about 0.2 mm under the hand's 20 N; 3 mm is MuJoCo's residual softness at
the stiffest stable contact time constant (measured: at most 2.7 mm over the bundled sets)."""


@pytest.mark.parametrize("name", DEMO_OBJECTS)
def test_a_sample_of_each_committed_set_succeeds_in_the_trial(name: str) -> None:
    obj, prims = committed(name)
    rows = sample_rows(prims, SAMPLE_ROWS)
    assert len(rows) == SAMPLE_ROWS
    # The sample reaches every stable pose and several grasp types.
    assert {int(prims.stable_poses[i]) for i in rows} == set(prims.stable_poses.tolist())
    assert len({prims.grasp_types[i] for i in rows}) >= min(4, len(set(prims.grasp_types)))
    items = [(int(prims.stable_poses[i]), Grasp.from_vector(prims.grasps[i])) for i in rows]
    outcomes = run_trials(obj, items, processes=2)
    wins = sum(o.success for o in outcomes)
    failed = [(rows[k], o.reason) for k, o in enumerate(outcomes) if not o.success]
    assert wins / len(rows) >= SUCCESS_FLOOR, f"failed rows (0-based): {failed}"
    # They hold by friction, not by fingers sunk into the part: under MuJoCo's default
    # contact softness the cinder block's primitives went 14.8 mm deep on the approach and
    # 18.4 mm gripping; with the rigid contacts every bundled primitive stays under 3 mm.
    deepest = max(
        max(o.approach_penetration_m or 0.0, o.grip_penetration_m or 0.0) for o in outcomes
    )
    assert deepest < MAX_PENETRATION_M, deepest


def _lines(name: str) -> list[str]:
    return (PRIMITIVES_DIR / f"{name}.csv").read_text().splitlines()


def test_reader_names_each_bad_row_and_why(tmp_path: Path) -> None:
    obj, _ = committed("pulley")
    lines = _lines("pulley")
    fields = lines[4].split(",")  # CSV line 5
    fields[6] = "half"
    lines[4] = ",".join(fields)
    fields = lines[8].split(",")  # CSV line 9: a stable pose the pulley does not have
    fields[12] = "7"
    lines[8] = ",".join(fields)
    bad = tmp_path / "pulley.csv"
    bad.write_text("\n".join(lines) + "\n")
    with pytest.raises(PrimitivesError) as info:
        read_primitives(bad, obj=obj)
    message = str(info.value)
    assert "line 5: qw is not a number ('half')" in message
    assert info.value.lines == (5,)
    # Once line 5 is fixed, the object check names line 9 and the poses there are.
    lines[4] = _lines("pulley")[4]
    bad.write_text("\n".join(lines) + "\n")
    with pytest.raises(PrimitivesError) as info:
        read_primitives(bad, obj=obj)
    assert "line 9: stable_pose 7: pulley has stable poses 0, 1" in str(info.value)
    assert info.value.lines == (9,)


def test_reader_rejects_a_plane_that_is_not_the_poses_table(tmp_path: Path) -> None:
    obj, _ = committed("cinder_block")
    lines = _lines("cinder_block")
    fields = lines[-1].split(",")  # the last row, of the last stable pose
    assert fields[12] != "0"
    fields[12] = "0"  # it keeps its own table plane, which is not pose 0's
    lines[-1] = ",".join(fields)
    bad = tmp_path / "block.csv"
    bad.write_text("\n".join(lines) + "\n")
    with pytest.raises(PrimitivesError) as info:
        read_primitives(bad, obj=obj)
    assert info.value.lines == (len(lines),)
    assert f"line {len(lines)}: table plane differs from stable pose 0's plane" in str(
        info.value
    )


def test_a_failed_write_leaves_the_old_file_whole(tmp_path: Path) -> None:
    _, prims = committed("pulley")
    path = tmp_path / "pulley.csv"
    write_primitives(path, prims)
    before = path.read_bytes()
    assert read_primitives(path).sha256 == prims.sha256
    broken = replace(prims, grasp_types=prims.grasp_types[:-1])  # one label short
    with pytest.raises(ValueError):
        write_primitives(path, broken)
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["pulley.csv"]
    assert before.decode().splitlines()[0] == ",".join(PRIMITIVE_COLUMNS)


def test_generator_keeps_only_successes_of_a_named_type() -> None:
    """A tiny table through `build_expert_set`: the rows it keeps carry the type's name and
    succeed when re-run."""
    gen = generator()
    obj, _ = committed("pulley")
    opposed = next(t for t in gen.GRASP_TYPES["pulley"] if t.name == "rim_opposed")
    small = replace(
        opposed, variants=gen.Variants(spreads=("pi/2", "0"), orbits_deg=(0.0, 90.0))
    )
    assert len(gen.expand(obj, small)) == 2 * 2 * len(small.placements)
    result = gen.build_expert_set(obj, [small], target=3, processes=1, progress=False)
    prims = result.primitives
    assert result.candidates == 8 and 0 < len(prims) <= 3
    assert set(prims.grasp_types) == {"rim_opposed"}
    again = run_trials(obj, [(int(s), Grasp.from_vector(g)) for s, g in
                             zip(prims.stable_poses, prims.grasps, strict=True)])
    assert all(o.success for o in again)
    kept = sum(k for *_, k in result.per_group.values())
    assert kept == len(prims) and result.successes >= len(prims)


def test_generator_script_help() -> None:
    done = subprocess.run(
        [sys.executable, str(ROOT / "assets" / "primitives.py"), "--help"],
        capture_output=True, text=True, timeout=60, env={**os.environ, "MUJOCO_GL": "egl"},
    )  # fmt: skip
    assert done.returncode == 0, done.stderr
    assert "--object" in done.stdout and "--target" in done.stdout


def test_spread_names_are_the_papers_values() -> None:
    expected = {"0": 0.0, "pi/6": math.pi / 6, "pi/4": math.pi / 4, "pi/2": math.pi / 2}
    assert generator().SPREAD == expected
