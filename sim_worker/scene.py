"""The trial scene as one compiled MuJoCo model: the table, one object and the gripper.

World frame: the table top is the plane z = 0, +z up. The object is a free body whose frame
is F_obj; its collision geometry is its convex hulls (never the raw mesh), its mass and
inertia come from the ObjectModel (computed from the watertight mesh). Compile once per
object and reuse the model for every trial (`sim_worker.trial.TrialRunner`).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import mujoco
import numpy as np
from numpy.typing import NDArray

from grasp.objects import ObjectModel
from sim_worker.gripper import CONTACT_SOLREF, GripperIndex, gripper_mjcf

TIMESTEP_S = 0.002
"""design.md section 4."""

IMPRATIO = 10.0
"""Friction-to-normal impedance ratio with the elliptic cone: MuJoCo's advice against
slip in grasping (documentation, "Computation: Contact"); design.md section 4."""

TABLE_HALF_SIZE_M = (0.5, 0.5, 0.05)
"""The table is a box 1 m x 1 m x 0.1 m whose top face is world z = 0."""

TABLE_FRICTION = 0.5
"""Table top (laminated wood / painted steel), Engineering ToolBox. Object geoms have a higher
contact priority, so object-table contacts use the object's value."""

OBJECT_PRIORITY = 1
"""Contact priority of object geoms over everything else. MuJoCo would combine frictions by
maximum, letting the rubber pads' 0.9 override the object's own value; with priority the
object's per-pair friction (its value against rubber pads, in object.json) and condim are
used in every contact it takes part in (also against the table and link shells, which is a
simplification: there the real value would be lower)."""

OBJECT_CONDIM = 4
"""Sliding plus torsional friction on object contacts (pads are condim 4, design.md 4)."""

OBJECT_BODY = "object"
OBJECT_JOINT = "object_free"
TABLE_GEOM = "table"

OFFSCREEN_SIZE_PX = (640, 480)
"""Offscreen framebuffer (width, height): the largest frame `sim_worker.render` draws."""

IntArray = NDArray[np.int64]
FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class Obstacle:
    """A static box in the world (tests use it to block a finger)."""

    name: str
    position_m: tuple[float, float, float]
    half_size_m: tuple[float, float, float]


@dataclass(frozen=True)
class ObjectIndex:
    body: int
    qpos: int
    dof: int
    geoms: IntArray


@dataclass(frozen=True)
class Scene:
    """A compiled scene and the ids the trial needs."""

    model: mujoco.MjModel
    gripper: GripperIndex
    object: ObjectIndex | None
    table_geom: int
    xml: str


def _v(values: Sequence[float] | FloatArray) -> str:
    return " ".join(f"{float(v):.9g}" for v in values)


def _object_xml(obj: ObjectModel) -> tuple[str, str]:
    """(asset, worldbody) MJCF of the object: hull meshes and a free body."""
    assets = []
    geoms = []
    friction = f"{obj.friction:.6g} 0.005 0.0001"
    for i, hull in enumerate(obj.hulls):
        points = np.asarray(hull, dtype=np.float64)
        if points.ndim != 2 or points.shape[1] != 3 or len(points) < 4:
            raise ValueError(f"object {obj.name!r}: hull {i} needs at least 4 3-D vertices")
        # inertia="convex": the body's inertia is given explicitly (from the watertight
        # mesh), hull volumes only have to be well defined for the compiler.
        assets.append(f'<mesh name="hull_{i}" inertia="convex" vertex="{_v(points.ravel())}"/>')
        geoms.append(
            f'<geom name="object_hull_{i}" type="mesh" mesh="hull_{i}" '
            f'priority="{OBJECT_PRIORITY}" condim="{OBJECT_CONDIM}" friction="{friction}" '
            f'solref="{_v(CONTACT_SOLREF)}" rgba="0.85 0.55 0.25 1"/>'
        )
    inertia = np.asarray(obj.inertia, dtype=np.float64)
    full = (
        inertia[0, 0], inertia[1, 1], inertia[2, 2], inertia[0, 1], inertia[0, 2], inertia[1, 2]
    )
    body = (
        f'<body name="{OBJECT_BODY}">\n<freejoint name="{OBJECT_JOINT}"/>\n'
        f'<inertial pos="{_v(obj.center_of_mass)}" mass="{obj.mass_kg:.9g}" '
        f'fullinertia="{_v(full)}"/>\n' + "\n".join(geoms) + "\n</body>\n"
    )
    return "\n".join(assets) + "\n", body


def scene_xml(obj: ObjectModel | None, obstacles: Sequence[Obstacle] = ()) -> str:
    """The full MJCF document of a trial scene (object optional, for gripper tests)."""
    grip = gripper_mjcf()
    assets, body = _object_xml(obj) if obj is not None else ("", "")
    tx, ty, tz = TABLE_HALF_SIZE_M
    obstacle_geoms = "".join(
        f'<geom name="{o.name}" type="box" pos="{_v(o.position_m)}" size="{_v(o.half_size_m)}" '
        'rgba="0.3 0.5 0.8 1"/>\n'
        for o in obstacles
    )
    width, height = OFFSCREEN_SIZE_PX
    return (
        '<mujoco model="grasp_trial">\n'
        '<compiler angle="radian" autolimits="true"/>\n'
        f'<option timestep="{TIMESTEP_S}" cone="elliptic" impratio="{IMPRATIO:g}" '
        'integrator="implicitfast"/>\n'
        f'<visual><global offwidth="{width}" offheight="{height}"/>'
        '<headlight ambient="0.35 0.35 0.35" diffuse="0.5 0.5 0.5"/></visual>\n'
        f"<default>\n{grip.default}</default>\n"
        "<asset>\n"
        '<texture type="skybox" builtin="gradient" rgb1="0.93 0.94 0.96" rgb2="0.62 0.66 0.72" '
        'width="64" height="64"/>\n'
        f'<material name="table" rgba="0.82 0.82 0.8 1"/>\n{assets}</asset>\n'
        "<worldbody>\n"
        '<light name="key" pos="0.4 -0.6 1.2" dir="-0.3 0.5 -1" diffuse="0.6 0.6 0.6"/>\n'
        f'<geom name="{TABLE_GEOM}" type="box" pos="0 0 {-tz:.9g}" size="{_v((tx, ty, tz))}" '
        f'material="table" friction="{TABLE_FRICTION:g} 0.005 0.0001" '
        f'solref="{_v(CONTACT_SOLREF)}"/>\n'
        f"{obstacle_geoms}{body}{grip.worldbody}</worldbody>\n"
        f"<tendon>\n{grip.tendon}</tendon>\n"
        f"<actuator>\n{grip.actuator}</actuator>\n"
        f"<equality>\n{grip.equality}</equality>\n"
        f"<contact>\n{grip.contact}</contact>\n"
        "</mujoco>\n"
    )


def build_scene(obj: ObjectModel | None, obstacles: Sequence[Obstacle] = ()) -> Scene:
    """Compile the scene; raises `ValueError` with MuJoCo's message if it does not compile."""
    xml = scene_xml(obj, obstacles)
    try:
        model = mujoco.MjModel.from_xml_string(xml)
    except ValueError as exc:
        name = obj.name if obj is not None else "(no object)"
        raise ValueError(f"scene for {name!r} does not compile: {exc}") from exc
    index = None
    if obj is not None:
        body = int(mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, OBJECT_BODY))
        joint = int(mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, OBJECT_JOINT))
        index = ObjectIndex(
            body=body,
            qpos=int(model.jnt_qposadr[joint]),
            dof=int(model.jnt_dofadr[joint]),
            geoms=np.flatnonzero(np.asarray(model.geom_bodyid) == body).astype(np.int64),
        )
    table = int(mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, TABLE_GEOM))
    return Scene(model, GripperIndex.of(model), index, table, xml)
