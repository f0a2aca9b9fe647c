"""Seeding primitives for a mesh nobody has seen: `python -m sim_worker seed`."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from collections import Counter
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
import trimesh

from grasp.meshes import prepare_object
from grasp.primitives import read_primitives
from grasp.vector import Grasp
from sim_worker.cli import main
from sim_worker.seed import (
    DEFAULT_MESH_DENSITY_KG_M3,
    DEFAULT_MESH_FRICTION,
    cluster_grasps,
    select_diverse,
)
from sim_worker.trial import run_trials

ROOT = Path(__file__).resolve().parents[2]
SEED_COUNT = 6
SEED_TRIALS = 120
"""A small candidate budget: a few seconds of trials."""


def box_with_handle() -> trimesh.Trimesh:
    """A 60 x 60 x 80 mm box with a loop handle on its +x side (manifold3d booleans)."""
    from manifold3d import Manifold

    body = Manifold.cube((0.06, 0.06, 0.08), center=True)
    outer = Manifold.cube((0.03, 0.014, 0.06), center=True).translate((0.042, 0.0, 0.0))
    inner = Manifold.cube((0.018, 0.03, 0.036), center=True).translate((0.039, 0.0, 0.0))
    solid = (body + (outer - inner)).to_mesh()
    return trimesh.Trimesh(
        np.asarray(solid.vert_properties)[:, :3], np.asarray(solid.tri_verts), process=True
    )


def cli(*args: str) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "MUJOCO_GL": "egl", "PYTHONPATH": str(ROOT)}
    return subprocess.run(
        [sys.executable, "-m", "sim_worker", *args],
        capture_output=True, text=True, timeout=180, cwd=ROOT, env=env,
    )  # fmt: skip


def test_seed_finds_successful_primitives_for_a_new_mesh(tmp_path: Path) -> None:
    mesh = box_with_handle()
    assert mesh.is_watertight
    stl = tmp_path / "handled_box.stl"
    mesh.export(stl)
    out = tmp_path / "seeded.csv"
    done = cli(
        "seed", "--mesh", str(stl), "--count", str(SEED_COUNT), "--out", str(out),
        "--max-trials", str(SEED_TRIALS), "--workers", "2", "--seed", "3",
    )  # fmt: skip
    assert done.returncode == 0, done.stderr
    summary = json.loads(done.stdout.strip().splitlines()[-1])
    assert summary["object"] == "handled_box"
    assert summary["primitives"] == SEED_COUNT
    assert 0 < summary["successes"] <= summary["trials"] <= SEED_TRIALS
    assert summary["proposed"] >= summary["trials"]
    # The same object the command prepared, so the rows can be checked against its poses.
    obj = prepare_object(
        "handled_box", trimesh.load_mesh(stl), density_kg_m3=DEFAULT_MESH_DENSITY_KG_M3,
        friction=DEFAULT_MESH_FRICTION,
    )  # fmt: skip
    prims = read_primitives(out, obj=obj)
    assert len(prims) == SEED_COUNT
    assert all(re.fullmatch(r"seed_c\d\d", t) for t in prims.grasp_types)
    # Balanced over the stable poses: the 6 rows are spread over at least 3 of them.
    per_pose = Counter(prims.stable_poses.tolist())
    assert len(per_pose) >= min(3, len(obj.stable_poses))
    assert max(per_pose.values()) <= 2
    items = [(int(s), Grasp.from_vector(g)) for s, g in zip(prims.stable_poses, prims.grasps,
                                                             strict=True)]
    assert all(o.success for o in run_trials(obj, items, processes=2))


def open_tube() -> trimesh.Trimesh:
    """A cylinder without its end caps: two 32-edge holes no repair can close."""
    tube = trimesh.creation.cylinder(radius=0.03, height=0.1, sections=32)
    side = np.abs(tube.face_normals[:, 2]) < 0.5
    return trimesh.Trimesh(tube.vertices, tube.faces[side])


def one_metre_box() -> trimesh.Trimesh:
    return trimesh.creation.box(extents=(1.0, 0.2, 0.2))


def ball() -> trimesh.Trimesh:
    """Rolls off every facet: no stable pose."""
    return trimesh.creation.icosphere(subdivisions=3, radius=0.04)


@pytest.mark.parametrize(
    ("make", "reason"),
    [
        (open_tube, "not watertight"),
        (one_metre_box, "larger than the 0.5 m"),
        (ball, "no stable resting pose"),
    ],
    ids=["open-tube", "one-metre-box", "ball"],
)
def test_bad_meshes_exit_2_with_the_reason(
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    make: Callable[[], trimesh.Trimesh],
    reason: str,
) -> None:
    stl = tmp_path / "part.stl"
    make().export(stl)
    out = tmp_path / "never.csv"
    code = main(["seed", "--mesh", str(stl), "--count", "3", "--out", str(out)])
    err = capsys.readouterr().err
    assert code == 2
    assert reason in err and str(stl) in err
    assert len(err.strip().splitlines()) == 1
    assert not out.exists()


@pytest.mark.parametrize(
    ("args", "words"),
    [
        (["--mesh", "missing.stl"], "cannot read the file"),
        (["--mesh", "notes.txt"], "unsupported mesh file type"),
        (["--object", "teapot"], "unknown object 'teapot'"),
        (["--object", "pulley", "--count", "0"], "--count must be at least 1"),
        (["--object", "pulley", "--out", "/proc/nowhere/x.csv"],
         "--out /proc/nowhere/x.csv: cannot write in /proc/nowhere"),
        (["--object", "pulley", "--out", "x.json"], "x.json: the file must end in .csv"),
        # os.access says yes to /proc: it ran the trials, then failed to write (exit 1).
        (["--object", "pulley", "--out", "/proc/x.csv"], "/proc/x.csv: cannot write in /proc"),
        (  # the part's own values would be used, silently
            ["--object", "pulley", "--density", "5", "--units", "mm"],
            "--density, --units: for --mesh only; --object pulley has its own",
        ),
        (["--object", "pulley", "--keep-pose", "1,0,0"], "--keep-pose: for --mesh only"),
    ],
)
def test_bad_arguments_exit_2_in_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], args: list[str], words: str
) -> None:
    (tmp_path / "notes.txt").write_text("not a mesh")
    argv = ["seed", "--count", "3", "--out", str(tmp_path / "x.csv")]
    argv += [str(tmp_path / a) if a in ("missing.stl", "notes.txt") else a for a in args]
    argv = [str(tmp_path / a) if a.startswith(("nowhere/", "x.json")) else a for a in argv]
    code = main(argv)
    err = capsys.readouterr().err
    assert code == 2, err
    assert words in err and len(err.strip().splitlines()) == 1


def test_a_named_pose_the_mesh_cannot_rest_in_exits_2_before_seeding(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    stl = tmp_path / "bar.stl"
    trimesh.creation.box(extents=(0.12, 0.04, 0.02)).export(stl)
    out = tmp_path / "never.csv"
    argv = ["seed", "--mesh", str(stl), "--count", "3", "--out", str(out)]
    assert main([*argv, "--keep-pose", "1,1,0"]) == 2
    err = capsys.readouterr().err
    assert "keep_poses[0]: the part does not rest with table normal" in err
    assert len(err.strip().splitlines()) == 1 and not out.exists()
    with pytest.raises(SystemExit) as usage:
        main([*argv, "--keep-pose", "up"])
    assert usage.value.code == 2 and "--keep-pose" in capsys.readouterr().err


def test_a_part_too_flat_to_pick_fails_saying_so_without_trials(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """A 1 mm plate prepares (two poses), but no surface point is high enough to aim at: it
    said 'no successful grasp in 0 trials (0 ... through the table, 0 ... inside)'."""
    stl = tmp_path / "plate.stl"
    trimesh.creation.box(extents=(0.1, 0.08, 0.001)).export(stl)
    code = main(["seed", "--mesh", str(stl), "--count", "3", "--out", str(tmp_path / "p.csv")])
    err = capsys.readouterr().err
    assert code == 1, err
    assert "no candidate grasp for plate: it stands at most 1.0 mm above the table" in err
    assert "too flat to pick from a table" in err


def test_selection_balances_poses_and_clusters() -> None:
    """One kind of grasp (200 near-copies) and two rare kinds (10 each) in pose 0, a few in
    pose 1: the pick is split over both poses and the rare kinds are not crowded out."""
    rng = np.random.default_rng(0)

    def kind(centre: list[float], spread: float, n: int) -> np.ndarray:
        g = np.zeros((n, 8))
        g[:, :3] = np.asarray(centre) + rng.normal(scale=0.002, size=(n, 3))
        g[:, 6] = 1.0
        g[:, 7] = spread
        return g

    grasps = np.concatenate(
        [
            kind([0.0, 0.0, 0.05], 0.0, 200),
            kind([0.1, 0.0, 0.05], np.pi / 2, 10),
            kind([0.0, 0.1, 0.05], np.pi / 4, 10),
            kind([0.0, 0.0, -0.05], 0.0, 6),
        ]
    )
    poses = np.asarray([0] * 220 + [1] * 6)
    labels = cluster_grasps(grasps, 4, seed=0)
    assert len(set(labels[:200].tolist())) == 1  # the common kind is one cluster
    chosen = select_diverse(grasps, poses, labels, 18)
    assert len(chosen) == len(set(chosen)) == 18
    picked_poses = Counter(poses[chosen].tolist())
    assert picked_poses == {0: 12, 1: 6}  # pose 1 has only 6: pose 0 takes the rest
    in_pose0 = [i for i in chosen if poses[i] == 0]
    common = sum(1 for i in in_pose0 if i < 200)
    assert common <= 4  # round-robin: 12 picks over 3 kinds, about 4 each
    assert sum(1 for i in in_pose0 if 200 <= i < 210) >= 4
    assert sum(1 for i in in_pose0 if 210 <= i < 220) >= 4


def test_a_resumed_seeding_replays_what_matches_its_checkpoint_and_tries_the_rest() -> None:
    """The checkpoint's record stops being replayed at the first proposal it does not hold
    (another mesh, other code): from there the trials run again, and the result is still the
    uninterrupted run's."""
    from dataclasses import replace as copy

    from grasp.objects import load_asset
    from sim_worker.seed import TriedGrasp, default_seed_config, seed_primitives

    obj = load_asset("pulley")  # its first batch of 8 proposals holds a success
    config = copy(default_seed_config(), batch_size=8, max_trials=16, time_budget_s=120.0)
    saved: list[list[TriedGrasp]] = []
    whole = seed_primitives(obj, 4, workers=1, config=config,
                            checkpoint=lambda tried, _s: saved.append(list(tried)))
    assert [len(s) for s in saved] == [8, 16] and whole.replayed == 0
    record = saved[0]
    moved = copy(record[5], grasp=record[5].grasp + np.array([0.001, 0, 0, 0, 0, 0, 0, 0]))
    resumed = seed_primitives(obj, 4, workers=1, config=config,
                              resume=[*record[:5], moved, *record[6:]], elapsed_s=3.0)
    assert resumed.replayed == 5
    assert [t.outcome["success"] for t in resumed.tried] == [
        t.outcome["success"] for t in whole.tried
    ]
    np.testing.assert_array_equal(resumed.primitives.grasps, whole.primitives.grasps)
    assert resumed.wall_seconds >= 3.0  # the earlier attempt's time counts against the budget
    # A run that had spent its time budget when it stopped: its batches are replayed all the
    # same (each started within the budget), and then it stops, as it would have.
    late = seed_primitives(obj, 4, workers=1, config=config, resume=record, elapsed_s=500.0)
    assert (late.replayed, late.trials, late.stopped) == (8, 8, "time budget")


def test_a_seeding_too_short_to_train_on_exits_1_and_keeps_its_file(tmp_path: Path) -> None:
    """It exited 0 with a one-row file that no training takes: a script could not tell."""
    stl = tmp_path / "handled_box.stl"
    box_with_handle().export(stl)
    out = tmp_path / "short.csv"
    done = cli("seed", "--mesh", str(stl), "--count", "200", "--out", str(out),
               "--max-trials", "16", "--workers", "2", "--seed", "3")  # fmt: skip
    assert done.returncode == 1, done.stderr
    assert "fewer than the 20 training needs; raise --max-trials" in done.stderr
    assert out.is_file() and json.loads(done.stdout.strip().splitlines()[-1])["primitives"] < 20
