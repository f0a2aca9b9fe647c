"""The committed demo objects (assets/objects/): realistic, consistent, and reproducible by
assets/build.py."""

from __future__ import annotations

import importlib.util
import json
import subprocess
import sys
from functools import cache
from pathlib import Path
from types import ModuleType

import numpy as np
import pytest
import trimesh
from manifold3d import Manifold, Mesh, OpType
from scipy.spatial import ConvexHull

from grasp.objects import OBJECTS_DIR, ObjectModel, asset_names, load_asset
from grasp.plane import plane_from_pose, signed_distance

ROOT = Path(__file__).resolve().parents[2]
BUILD_SCRIPT = ROOT / "assets" / "build.py"
NAMES = ("bent_pipe", "pulley", "cinder_block")

EXPECTED_EXTENTS_MM = {
    "bent_pipe": (110.0, 110.0, 50.0),
    "pulley": (100.0, 100.0, 30.0),
    "cinder_block": (160.0, 80.0, 80.0),
}
MAX_MASS_KG = 1.5
"""Fingertips push 20 N each ([BH-DS]); the brief keeps every demo object below 1.5 kg."""

HULL_UNION_BAND = (1.0, 1.6)
"""Hull union volume over mesh volume: the pieces cover the solid and may fill only the
sector chords (bores and face recesses), never more than 60 % of the solid's volume."""


@cache
def build_module() -> ModuleType:
    spec = importlib.util.spec_from_file_location("assets_build", BUILD_SCRIPT)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # its dataclasses look their module up by name
    spec.loader.exec_module(module)
    return module


@cache
def asset(name: str) -> ObjectModel:
    return load_asset(name)


def to_manifold(vertices: np.ndarray, faces: np.ndarray) -> Manifold:
    return Manifold(
        Mesh(vert_properties=np.asarray(vertices, np.float32), tri_verts=faces.astype(np.uint32))
    )


def inside_some_hull(hulls: tuple[np.ndarray, ...], points: np.ndarray) -> np.ndarray:
    inside = np.zeros(len(points), dtype=bool)
    for hull in hulls:
        eq = ConvexHull(hull).equations
        inside |= np.all(points @ eq[:, :3].T + eq[:, 3] <= 1e-9, axis=1)
    return inside


def test_all_three_demo_objects_are_bundled() -> None:
    assert set(NAMES) <= set(asset_names())


@pytest.mark.parametrize("name", NAMES)
def test_mesh_is_watertight_and_realistically_sized(name: str) -> None:
    obj = asset(name)
    mesh = trimesh.Trimesh(obj.vertices, obj.faces, process=False)
    assert mesh.is_watertight and mesh.is_winding_consistent and mesh.volume > 0
    assert np.allclose(obj.extents_m * 1000, EXPECTED_EXTENTS_MM[name], atol=0.5)


@pytest.mark.parametrize("name", NAMES)
def test_mass_properties_match_density_and_mesh(name: str) -> None:
    obj = asset(name)
    mesh = trimesh.Trimesh(obj.vertices, obj.faces, process=False)
    mesh.density = obj.density_kg_m3
    assert obj.mass_kg == pytest.approx(obj.density_kg_m3 * mesh.volume, rel=1e-9)
    assert 0.05 < obj.mass_kg < MAX_MASS_KG
    assert np.allclose(obj.center_of_mass, mesh.center_mass, atol=1e-9)
    assert np.allclose(obj.inertia, mesh.moment_inertia, rtol=1e-6, atol=1e-12)
    assert np.all(np.linalg.eigvalsh(np.asarray(obj.inertia)) > 0)
    meta = json.loads((OBJECTS_DIR / name / "object.json").read_text())
    for key in ("frame", "density_source", "friction_source", "description"):
        assert meta["properties"][key], key


@pytest.mark.parametrize("name", NAMES)
def test_every_stable_pose_rests_the_mesh_on_its_plane(name: str) -> None:
    obj = asset(name)
    probabilities = [p.probability for p in obj.stable_poses]
    assert len(obj.stable_poses) >= 2
    assert probabilities == sorted(probabilities, reverse=True)
    assert sum(probabilities) == pytest.approx(1.0)
    for pose in obj.stable_poses:
        heights = signed_distance(pose.plane, obj.vertices)
        assert heights.min() == pytest.approx(0.0, abs=1e-6)
        assert np.allclose(pose.plane, plane_from_pose(pose.transform()), atol=1e-12)
        # The centre of mass stands over the support polygon (the hull of the vertices on
        # the table), at least 1 mm inside its edges: the pose really rests.
        t = pose.transform()
        world = obj.vertices @ t[:3, :3].T + t[:3, 3]
        support = ConvexHull(world[world[:, 2] < 1e-5][:, :2])
        com = (t[:3, :3] @ np.asarray(obj.center_of_mass) + t[:3, 3])[:2]
        assert (support.equations[:, :2] @ com + support.equations[:, 2]).max() < -0.001


def test_pose_counts_and_their_shapes() -> None:
    # Pulley: flat on either face (its rim is unstable for trimesh, < 0.05).
    pulley = asset("pulley")
    assert [abs(p.plane[2]) for p in pulley.stable_poses] == pytest.approx([1.0, 1.0])
    # Cinder block: holes vertical or on a long side (4 x 0.218), on an end (2 x 0.064).
    block = asset("cinder_block")
    assert len(block.stable_poses) == 6
    assert abs(block.stable_poses[-1].plane[0]) == pytest.approx(1.0)
    # Elbow: lying on either side of its mirror plane, tipped onto the bend because the
    # sockets are fatter than the body. Standing on both socket mouths (two rim points;
    # trimesh finds it on the tessellation at p = 0.084) is dropped as marginal.
    pipe = asset("bent_pipe")
    assert len(pipe.stable_poses) == 2
    assert pipe.stable_poses[0].plane[2] == pytest.approx(-pipe.stable_poses[1].plane[2])
    assert abs(pipe.stable_poses[0].plane[2]) > 0.95
    for name in NAMES:
        assert min(asset(name).properties["stable_pose_support_tipping_deg"]) >= 5.0


def settle_in_mujoco(
    obj: ObjectModel, pose_index: int, seconds: float = 2.0
) -> tuple[float, float]:
    """Drop the object's hulls on a plane in a stable pose; return (moved m, turned rad)."""
    import mujoco

    from grasp import quaternion as quat

    def v(a: object) -> str:
        return " ".join(f"{x:.9g}" for x in np.ravel(np.asarray(a)))

    inertia = np.asarray(obj.inertia)
    full = [
        inertia[0, 0],
        inertia[1, 1],
        inertia[2, 2],
        inertia[0, 1],
        inertia[0, 2],
        inertia[1, 2],
    ]
    meshes = "".join(
        f'<mesh name="h{i}" inertia="convex" vertex="{v(h)}"/>' for i, h in enumerate(obj.hulls)
    )
    geoms = "".join(
        f'<geom type="mesh" mesh="h{i}" condim="4" friction="{obj.friction} 0.005 0.0001"/>'
        for i in range(len(obj.hulls))
    )
    xml = f"""<mujoco><option timestep="0.002" cone="elliptic" impratio="10"/>
      <asset>{meshes}</asset><worldbody><geom type="plane" size="1 1 0.1"/>
      <body><freejoint/><inertial pos="{v(obj.center_of_mass)}" mass="{obj.mass_kg}"
      fullinertia="{v(full)}"/>{geoms}</body></worldbody></mujoco>"""
    model = mujoco.MjModel.from_xml_string(xml)
    data = mujoco.MjData(model)
    t = obj.stable_pose(pose_index).transform()
    data.qpos[:3] = t[:3, 3]
    data.qpos[3:7] = quat.to_wxyz(quat.from_matrix(t[:3, :3]))
    start = data.qpos.copy()
    for _ in range(int(seconds / model.opt.timestep)):
        mujoco.mj_step(model, data)
    turned = quat.angle_between(quat.from_wxyz(start[3:7]), quat.from_wxyz(data.qpos[3:7]))
    return float(np.linalg.norm(data.qpos[:3] - start[:3])), float(turned)


@pytest.mark.parametrize("name", NAMES)
def test_every_stable_pose_stays_put_in_mujoco(name: str) -> None:
    obj = asset(name)
    for pose in obj.stable_poses:
        moved, turned = settle_in_mujoco(obj, pose.index)
        assert moved < 0.001 and turned < np.radians(1.0), (pose.index, moved, turned)


@pytest.mark.parametrize("name", NAMES)
def test_hulls_cover_the_solid_and_stay_modest(name: str) -> None:
    obj = asset(name)
    assert 1 <= len(obj.hulls) <= 25
    assert max(len(h) for h in obj.hulls) <= 200
    solid = to_manifold(obj.vertices, obj.faces)
    union = Manifold.batch_boolean([Manifold.hull_points(h) for h in obj.hulls], OpType.Add)
    uncovered = (solid - union).volume()
    assert uncovered < 1e-3 * solid.volume()  # no gap a finger could pass through
    low, high = HULL_UNION_BAND
    assert low - 1e-6 <= union.volume() / solid.volume() <= high


@pytest.mark.parametrize(
    ("name", "free_points"),
    [
        # The pulley's bore along its axle, and the middle of the groove.
        ("pulley", [(0, 0, -0.014), (0, 0, 0), (0, 0, 0.014), (0.048, 0, 0)]),
        # The cinder block's two through holes, top to bottom.
        (
            "cinder_block",
            [(x, y, z) for x in (-0.035, 0.035) for y in (-0.02, 0.02) for z in (-0.039, 0, 0.039)],
        ),  # fmt: skip
        # The elbow's bore: both socket mouths, the socket bottoms and the middle of the bend.
        (
            "bent_pipe",
            [(0.084, 0, 0), (0, 0.084, 0), (0.056, 0, 0), (0.055 - 0.055 / 2**0.5,) * 2 + (0,)],
        ),
    ],
)
def test_hollow_features_stay_hollow_for_collision(
    name: str, free_points: list[tuple[float, ...]]
) -> None:
    obj = asset(name)
    points = np.asarray(free_points, dtype=np.float64)
    assert not inside_some_hull(obj.hulls, points).any()
    mesh = trimesh.Trimesh(obj.vertices, obj.faces, process=False)
    assert not mesh.contains(points).any()


@pytest.mark.parametrize("name", NAMES)
def test_build_script_reproduces_the_committed_object(name: str) -> None:
    """The geometry bit for bit, the derived figures to 1e-12 (`same_build`: trimesh's sums
    may differ in their last bit from one machine to the next); `--check` asks the same."""
    module = build_module()
    assert module.same_build(module.build(name), asset(name))
    moved = asset(name).metadata_json()
    moved["stable_poses"][0]["plane"][3] += 1e-9  # a real change is not within it
    assert not module._same_tree(moved, asset(name).metadata_json())


def test_build_script_cli() -> None:
    run = [sys.executable, str(BUILD_SCRIPT)]
    helped = subprocess.run([*run, "--help"], capture_output=True, text=True, check=False)
    assert helped.returncode == 0 and "assets/objects" in helped.stdout
    bad = subprocess.run([*run, "teapot"], capture_output=True, text=True, check=False)
    assert bad.returncode == 2
    assert bad.stderr.strip().count("\n") == 0 and "unknown object 'teapot'" in bad.stderr
