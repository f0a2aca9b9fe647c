"""Objects built in code (a box, a cylinder) for the simulator tests: their hulls are their own
vertices and their inertia the closed-form one, so a test does not depend on bundled assets."""

from __future__ import annotations

import os
import sqlite3
import time
from typing import Protocol

# MuJoCo picks its GL backend when first imported; the render tests need EGL (headless).
os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402
import pytest  # noqa: E402
import trimesh  # noqa: E402
from sqlalchemy.engine import make_url  # noqa: E402

from grasp.objects import ObjectModel, StablePose, asset_names  # noqa: E402
from grasp.plane import pose_from_plane  # noqa: E402

PVC_DENSITY_KG_M3 = 1400.0
RUBBER_ON_PVC_FRICTION = 0.8


def _pose(index: int, probability: float, plane: list[float]) -> StablePose:
    transform = pose_from_plane(plane)
    return StablePose(
        index=index,
        probability=probability,
        plane=(plane[0], plane[1], plane[2], plane[3]),
        world_from_obj=tuple(tuple(float(v) for v in row) for row in transform),
    )


def box_object(
    size_m: tuple[float, float, float] = (0.05, 0.05, 0.08),
    *,
    name: str = "test_box",
    density_kg_m3: float = PVC_DENSITY_KG_M3,
    friction: float = RUBBER_ON_PVC_FRICTION,
    mass_kg: float | None = None,
) -> ObjectModel:
    """A box centred on F_obj; stable pose 0 rests on its -z face, pose 1 on its -y face."""
    sx, sy, sz = size_m
    mesh = trimesh.creation.box(extents=size_m)
    mass = mass_kg if mass_kg is not None else density_kg_m3 * sx * sy * sz
    inertia = np.diag(
        [mass / 12 * (sy**2 + sz**2), mass / 12 * (sx**2 + sz**2), mass / 12 * (sx**2 + sy**2)]
    )
    return ObjectModel(
        name=name,
        vertices=np.asarray(mesh.vertices, dtype=np.float64),
        faces=np.asarray(mesh.faces, dtype=np.int64),
        hulls=(np.asarray(mesh.vertices, dtype=np.float64),),
        stable_poses=(
            _pose(0, 0.6, [0.0, 0.0, 1.0, sz / 2]),
            _pose(1, 0.4, [0.0, 1.0, 0.0, sy / 2]),
        ),
        mass_kg=mass,
        density_kg_m3=mass / (sx * sy * sz),
        friction=friction,
        center_of_mass=(0.0, 0.0, 0.0),
        inertia=tuple((float(r[0]), float(r[1]), float(r[2])) for r in inertia),
        material="PVC (test)",
    )


def cylinder_object(
    radius_m: float = 0.03,
    height_m: float = 0.10,
    *,
    name: str = "test_cylinder",
    density_kg_m3: float = PVC_DENSITY_KG_M3,
    friction: float = RUBBER_ON_PVC_FRICTION,
    sections: int = 24,
) -> ObjectModel:
    """An upright cylinder (axis z, centred on F_obj) standing on its -z face (pose 0)."""
    mesh = trimesh.creation.cylinder(radius=radius_m, height=height_m, sections=sections)
    volume = float(mesh.volume)
    mass = density_kg_m3 * volume
    ixx = mass / 12 * (3 * radius_m**2 + height_m**2)
    izz = mass / 2 * radius_m**2
    return ObjectModel(
        name=name,
        vertices=np.asarray(mesh.vertices, dtype=np.float64),
        faces=np.asarray(mesh.faces, dtype=np.int64),
        hulls=(np.asarray(mesh.vertices, dtype=np.float64),),
        stable_poses=(_pose(0, 1.0, [0.0, 0.0, 1.0, height_m / 2]),),
        mass_kg=mass,
        density_kg_m3=density_kg_m3,
        friction=friction,
        center_of_mass=(0.0, 0.0, 0.0),
        inertia=((ixx, 0.0, 0.0), (0.0, ixx, 0.0), (0.0, 0.0, izz)),
        material="PVC (test)",
    )


@pytest.fixture(scope="session")
def test_box() -> ObjectModel:
    return box_object()


@pytest.fixture(scope="session")
def test_cylinder() -> ObjectModel:
    return cylinder_object()


GOOD_BOX_GRASP = "0,0,0.045,1,0,0,0,0"
"""Top-down on the upright test box (pose 0): palm 55 mm above its top, spread 0, three
fingers on its faces."""

DEMO_OBJECTS = ("pulley", "cinder_block", "bent_pipe")


def require_asset(name: str) -> None:
    if name not in asset_names():
        pytest.skip(f"bundled asset {name!r} is not built (run assets/build.py)")


class _Beat(Protocol):
    def start(self) -> None: ...
    def stop(self) -> None: ...
    def is_alive(self) -> bool: ...


def seconds_to_stop_while_locked(database_url: str, beat: _Beat) -> float:
    """Start `beat` (a heartbeat thread) while another connection holds the SQLite file's
    write lock, and stop it once a beat is waiting for that lock: how long `stop` took
    (the thread has ended)."""
    holder = sqlite3.connect(make_url(database_url).database or "", isolation_level=None)
    try:
        holder.execute("BEGIN EXCLUSIVE")
        beat.start()
        time.sleep(0.3)  # a beat is waiting for the lock
        started = time.monotonic()
        beat.stop()
        stopped_s = time.monotonic() - started
        assert not beat.is_alive()
        return stopped_s
    finally:
        holder.execute("ROLLBACK")
        holder.close()
