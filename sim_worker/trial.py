"""The grasp trial (design.md section 6): the project's ground truth for "this grasp works".

One trial, for one grasp of one object in one stable pose:

1. The object rests in the stable pose on the table and settles (the settled state is cached
   per stable pose: it does not depend on the grasp).
2. Pre-grasp: the hand at the grasp pose moved back `pre_grasp_distance_m` along its approach
   axis, fingers open, spread set. Penetration of the table or the object by more than
   `pregrasp_penetration_m` -> `collision_pregrasp`.
3. Straight-line approach to the grasp pose. Hand-table contact, or the object pushed by more
   than `approach_push_m` / `approach_push_deg` -> `collision_approach`.
4. Close with the ramped command; each finger's proximal joint is locked once it stalls (the
   worm gear), until every finger has stalled.
5. Lift, shake, hold.
6. Success when the object rose at least `success_lift_fraction` x the lift and moved less
   than `slip_limit_m` and `slip_limit_deg` relative to the palm from the end of closing to
   the end of the hold; else `dropped` (not lifted) or `slipped` (lifted, moved in the hand).

The hand target is the F_grip pose: world_from_grip = stable_pose.transform() @ grasp.transform()
(the nominal stable pose, so settling drift and perturbations are errors the grasp must absorb).
The loop drives the mocap and the controls once per `control_steps` physics steps, the
command period of the robot's arm controller, and steps MuJoCo in chunks in between.

Deterministic: the same object, stable pose, grasp, seed, perturbation and config give the
same outcome (all fields but `wall_seconds`). The seed chooses the shake direction.
"""

from __future__ import annotations

import logging
import math
import os
import signal
import threading
import time
import weakref
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass, field
from multiprocessing import get_context
from typing import Any, Protocol

import mujoco
import numpy as np
from numpy.typing import NDArray

from grasp import gripper as dims
from grasp import quaternion as quat
from grasp.objects import ObjectModel
from grasp.vector import Grasp
from sim_worker import gripper as hand
from sim_worker.gripper import GripperIndex
from sim_worker.scene import Scene, build_scene

log = logging.getLogger(__name__)

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

TRIAL_PROTOCOL_VERSION = "2"
"""Bump when anything changes what a trial measures; stored outcomes carry it. 2: rigid
contacts (`sim_worker.gripper.CONTACT_SOLREF`) instead of MuJoCo's default softness."""

SUCCESS = "success"
COLLISION_PREGRASP = "collision_pregrasp"
COLLISION_APPROACH = "collision_approach"
DROPPED = "dropped"
SLIPPED = "slipped"
REASONS = (SUCCESS, COLLISION_PREGRASP, COLLISION_APPROACH, DROPPED, SLIPPED)

PARK_POSITION_M = (0.0, 0.0, 1.5)
"""Where the hand waits while the object settles: far above the table and any object."""

SETTLE_MOVED_WARNING_M = 0.01
"""Log a warning when settling moves an object this far from its stable pose."""


def sim_version() -> str:
    return f"mujoco-{mujoco.__version__}+trial-{TRIAL_PROTOCOL_VERSION}"


@dataclass(frozen=True)
class TrialConfig:
    """Every setting of the trial protocol; units in the names."""

    settle_time_s: float = 0.6
    pre_grasp_distance_m: float = dims.PRE_GRASP_DISTANCE_M
    pregrasp_penetration_m: float = 0.001
    approach_time_s: float = 0.5
    approach_push_m: float = 0.01
    approach_push_deg: float = 10.0
    close_time_s: float = dims.CLOSE_TIME_S
    """The finger command ramps over the whole tendon travel in this time."""
    close_timeout_s: float = 2.5
    """Closing ends at the latest this long after it starts, stalled or not."""
    stall_speed_rad_s: float = 0.1
    """A joint slower than this is still."""
    stall_time_s: float = 0.04
    """A finger still for this long, pushing harder than the distal breakaway, has stalled."""
    lift_height_m: float = 0.15
    lift_time_s: float = 1.0
    shake_amplitude_m: float = 0.02
    shake_frequency_hz: float = 2.0
    shake_time_s: float = 1.0
    shake_rotation_deg: float = 5.0
    shake_ramp_s: float = 0.125
    """Raised-cosine fade in and out of the shake (a quarter period), so it starts smoothly."""
    shake_elevation_deg: float = 45.0
    """The shake direction rises this much above the horizontal (azimuth from the seed)."""
    hold_time_s: float = 0.5
    success_lift_fraction: float = 0.8
    slip_limit_m: float = 0.03
    slip_limit_deg: float = 15.0
    control_steps: int = 4
    """Physics steps per control update: 8 ms, a 125 Hz arm command rate (UR CB3)."""
    drop_check_s: float = 0.2
    """How often lift, shake and hold check whether the object has left the hand."""


def default_trial_config() -> TrialConfig:
    return TrialConfig()


@dataclass(frozen=True)
class TrialOutcome:
    """The record of one trial (design.md section 6)."""

    success: bool
    reason: str
    lift_height_m: float
    slip_m: float
    slip_deg: float
    contacts: int
    """Fingers in contact with the object at the end."""
    sim_seconds: float
    """Simulated time from the pre-grasp to the end (settling excluded: it is cached)."""
    wall_seconds: float
    sim_version: str
    approach_penetration_m: float | None = None
    """Deepest hand-object penetration of the approach (the contacts' depth, MuJoCo's soft
    contacts: fingers pressing the part sink into it); None in records made before it was
    measured."""
    grip_penetration_m: float | None = None
    """The same from the start of closing to the end of the trial (looked at every
    `GRIP_DEPTH_EVERY` control periods); None when the trial ended before closing."""

    def to_json(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> TrialOutcome:
        return cls(
            success=bool(data["success"]),
            reason=str(data["reason"]),
            lift_height_m=float(data["lift_height_m"]),
            slip_m=float(data["slip_m"]),
            slip_deg=float(data["slip_deg"]),
            contacts=int(data["contacts"]),
            sim_seconds=float(data["sim_seconds"]),
            wall_seconds=float(data["wall_seconds"]),
            sim_version=str(data["sim_version"]),
            approach_penetration_m=_optional_float(data.get("approach_penetration_m")),
            grip_penetration_m=_optional_float(data.get("grip_penetration_m")),
        )


def _optional_float(value: Any) -> float | None:
    return None if value is None else float(value)


def _rounded(value: float | None) -> float | None:
    return None if value is None else round(value, 6)


FRICTION_SCALE_RANGE = (0.8, 1.2)
MASS_SCALE_RANGE = (0.8, 1.2)
POSITION_OFFSET_M = 0.003
YAW_OFFSET_RAD = math.radians(2.0)


@dataclass(frozen=True)
class Perturbation:
    """Small errors of the real world: friction and mass scales, and the object displaced on
    the table (horizontally and about the vertical through its centre of mass)."""

    friction_scale: float = 1.0
    mass_scale: float = 1.0
    offset_m: tuple[float, float] = (0.0, 0.0)
    yaw_rad: float = 0.0

    @classmethod
    def sample(cls, rng: np.random.Generator) -> Perturbation:
        """Friction x U(0.8, 1.2), mass x U(0.8, 1.2), +/-3 mm in x and y, +/-2 deg of yaw."""
        offset = rng.uniform(-POSITION_OFFSET_M, POSITION_OFFSET_M, size=2)
        return cls(
            friction_scale=float(rng.uniform(*FRICTION_SCALE_RANGE)),
            mass_scale=float(rng.uniform(*MASS_SCALE_RANGE)),
            offset_m=(float(offset[0]), float(offset[1])),
            yaw_rad=float(rng.uniform(-YAW_OFFSET_RAD, YAW_OFFSET_RAD)),
        )


class TrialObserver(Protocol):
    """Watches a trial: `phase` after each stage, `chunk` before each block of physics steps."""

    def phase(self, name: str, model: mujoco.MjModel, data: mujoco.MjData) -> None: ...

    def chunk(self, model: mujoco.MjModel, data: mujoco.MjData, nstep: int) -> None: ...


GRIP_DEPTH_EVERY = 4
"""Control periods between two looks at the grip's penetration (32 ms, shorter than any of
the fingers' or the shake's motions)."""

PHASES = ("pre-grasp", "approach", "closed", "lifted", "shaking", "held")
"""Names `TrialObserver.phase` receives, in order (a trial that ends early stops sending)."""


def _min_jerk(n: int) -> FloatArray:
    """Fractions 0..1 of a minimum-jerk move at the end of each of `n` control periods."""
    tau = np.arange(1, n + 1, dtype=np.float64) / n
    return 10 * tau**3 - 15 * tau**4 + 6 * tau**5


def _pose_to_qpos(transform: FloatArray) -> FloatArray:
    return np.concatenate([transform[:3, 3], quat.to_wxyz(quat.from_matrix(transform[:3, :3]))])


def _rotation_angle_deg(a: FloatArray, b: FloatArray) -> float:
    cos = (np.trace(a.T @ b) - 1.0) / 2.0
    return math.degrees(math.acos(float(np.clip(cos, -1.0, 1.0))))


@dataclass
class _Masks:
    """Per-geom lookups for contact classification."""

    hand: NDArray[np.bool_]
    obj: NDArray[np.bool_]
    table: NDArray[np.bool_]
    finger: IntArray
    """0 for geoms of no finger link, else the finger id."""
    hand_boxes: IntArray = field(default_factory=lambda: np.zeros(0, np.int64))
    hand_cylinders: IntArray = field(default_factory=lambda: np.zeros(0, np.int64))


@dataclass(frozen=True)
class _CarryPath:
    pos: FloatArray
    quat: FloatArray
    """wxyz, MuJoCo order."""
    lifted: int
    """Index of the last period of the lift."""
    shake: int
    """Number of periods of the shake."""


class TrialRunner:
    """Compiles the scene for one object once and runs trials on it (not thread-safe: one
    runner per thread or process)."""

    def __init__(self, obj: ObjectModel, config: TrialConfig | None = None) -> None:
        self.obj = obj
        self.config = config or default_trial_config()
        if self.config.control_steps < 1:
            raise ValueError("control_steps must be at least 1")
        self.scene: Scene = build_scene(obj)
        if self.scene.object is None:  # build_scene always indexes a given object
            raise RuntimeError("scene has no object")
        self.model = self.scene.model
        self.data = mujoco.MjData(self.model)
        self._object = self.scene.object
        self._grip = self.scene.gripper
        m = self.model
        ngeom = m.ngeom
        masks = _Masks(
            hand=np.zeros(ngeom, bool),
            obj=np.zeros(ngeom, bool),
            table=np.zeros(ngeom, bool),
            finger=np.zeros(ngeom, np.int64),
        )
        masks.hand[self._grip.hand_geoms] = True
        masks.obj[self._object.geoms] = True
        masks.table[self.scene.table_geom] = True
        for finger, geoms in zip(dims.FINGER_IDS, self._grip.finger_geoms, strict=True):
            masks.finger[geoms] = finger
        types = np.asarray(m.geom_type)[self._grip.hand_geoms]
        masks.hand_boxes = self._grip.hand_geoms[types == mujoco.mjtGeom.mjGEOM_BOX]
        masks.hand_cylinders = self._grip.hand_geoms[types == mujoco.mjtGeom.mjGEOM_CYLINDER]
        if len(masks.hand_boxes) + len(masks.hand_cylinders) != len(self._grip.hand_geoms):
            raise RuntimeError("hand geoms must be boxes or cylinders (table check)")
        self._masks = masks
        self._nominal_friction = np.array(m.geom_friction[self._object.geoms])
        self._nominal_mass = float(m.body_mass[self._object.body])
        self._nominal_inertia = np.array(m.body_inertia[self._object.body])
        self._nominal_proximal_range = np.array(m.jnt_range[self._grip.proximal_joints])
        self._settled: dict[int, FloatArray] = {}
        self._hand_dofs = np.arange(self._grip.hand_dof, self._grip.hand_dof + 6)

    # --- setup -------------------------------------------------------------------------------

    def settled_qpos(self, stable_pose: int) -> FloatArray:
        """The object's free-joint qpos after settling in `stable_pose` (cached)."""
        if stable_pose in self._settled:
            return self._settled[stable_pose].copy()
        pose = self.obj.stable_pose(stable_pose)
        m, d, cfg = self.model, self.data, self.config
        self._apply_perturbation(Perturbation())
        mujoco.mj_resetData(m, d)
        start = _pose_to_qpos(pose.transform())
        d.qpos[self._object.qpos : self._object.qpos + 7] = start
        self._place_hand(np.array(PARK_POSITION_M), np.array([1.0, 0.0, 0.0, 0.0]), 0.0)
        mujoco.mj_step(m, d, nstep=max(1, round(cfg.settle_time_s / m.opt.timestep)))
        settled = np.array(d.qpos[self._object.qpos : self._object.qpos + 7])
        moved = float(np.linalg.norm(settled[:3] - start[:3]))
        if moved > SETTLE_MOVED_WARNING_M:
            log.warning(
                "object %s moved %.1f mm while settling in stable pose %d",
                self.obj.name, moved * 1e3, stable_pose,
            )
        self._settled[stable_pose] = settled
        return settled.copy()

    def _apply_perturbation(self, p: Perturbation) -> None:
        m, ob = self.model, self._object
        m.geom_friction[ob.geoms, 0] = self._nominal_friction[:, 0] * p.friction_scale
        m.body_mass[ob.body] = self._nominal_mass * p.mass_scale
        m.body_inertia[ob.body] = self._nominal_inertia * p.mass_scale

    def _place_hand(self, position: FloatArray, quat_wxyz: FloatArray, spread: float) -> None:
        """Hand at a pose, fingers open (ratchets released), spread set and commanded."""
        d, g = self.data, self._grip
        self.model.jnt_range[g.proximal_joints] = self._nominal_proximal_range
        d.mocap_pos[g.mocap] = position
        d.mocap_quat[g.mocap] = quat_wxyz
        d.qpos[g.hand_qpos : g.hand_qpos + 3] = position
        d.qpos[g.hand_qpos + 3 : g.hand_qpos + 7] = quat_wxyz
        d.qpos[g.spread_qpos] = spread
        d.ctrl[g.spread_actuator] = spread
        d.qpos[g.proximal_qpos] = 0.0
        d.qpos[g.distal_qpos] = 0.0
        d.ctrl[g.close_actuators] = 0.0

    # --- measurements ------------------------------------------------------------------------

    def _contacts(self) -> tuple[IntArray, IntArray, FloatArray]:
        d = self.data
        n = d.ncon
        pairs = d.contact.geom[:n]
        return pairs[:, 0], pairs[:, 1], d.contact.dist[:n]

    def _hand_contact_depths(self, *others: NDArray[np.bool_]) -> tuple[float, ...]:
        """For each of `others` (geom flags), the deepest penetration (m, >= 0) between hand
        geoms and the geoms it flags, -1 when none touch; the contacts read once."""
        g1, g2, dist = self._contacts()
        hand = self._masks.hand
        depths = []
        for other in others:
            hit = (hand[g1] & other[g2]) | (hand[g2] & other[g1])
            depths.append(float(max(0.0, -dist[hit].min())) if hit.any() else -1.0)
        return tuple(depths)

    def _fingers_on_object(self) -> int:
        g1, g2, _ = self._contacts()
        obj, finger = self._masks.obj, self._masks.finger
        ids = np.concatenate([finger[g2][obj[g1]], finger[g1][obj[g2]]])
        return int(np.count_nonzero(np.unique(ids)))

    def _hand_touches_object(self) -> bool:
        g1, g2, _ = self._contacts()
        hand, obj = self._masks.hand, self._masks.obj
        return bool(np.any((hand[g1] & obj[g2]) | (hand[g2] & obj[g1])))

    def _lowest_hand_point_z(self) -> float:
        """Lowest world z of any hand geom (boxes and cylinders, exact)."""
        m, d, mk = self.model, self.data, self._masks
        low = math.inf
        if len(mk.hand_boxes):
            b = mk.hand_boxes
            xmat = d.geom_xmat[b].reshape(-1, 3, 3)
            reach = np.sum(np.abs(xmat[:, 2, :]) * m.geom_size[b], axis=1)
            low = min(low, float(np.min(d.geom_xpos[b, 2] - reach)))
        if len(mk.hand_cylinders):
            c = mk.hand_cylinders
            axis_z = np.abs(d.geom_xmat[c, 8])
            radius, half = m.geom_size[c, 0], m.geom_size[c, 1]
            reach = half * axis_z + radius * np.sqrt(np.clip(1 - axis_z**2, 0.0, 1.0))
            low = min(low, float(np.min(d.geom_xpos[c, 2] - reach)))
        return low

    def _object_pose(self) -> tuple[FloatArray, FloatArray]:
        """World centre of mass and rotation of the object."""
        b = self._object.body
        return np.array(self.data.xipos[b]), np.array(self.data.xmat[b]).reshape(3, 3)

    def _object_in_hand(self) -> tuple[FloatArray, FloatArray]:
        """Object centre of mass and rotation in the palm (hand body) frame."""
        d, h = self.data, self._grip.hand_body
        hand_r = np.array(d.xmat[h]).reshape(3, 3)
        com, rot = self._object_pose()
        return hand_r.T @ (com - d.xpos[h]), hand_r.T @ rot

    # --- the trial ---------------------------------------------------------------------------

    def run(
        self,
        stable_pose: int,
        grasp: Grasp,
        seed: int = 0,
        perturbation: Perturbation | None = None,
        observer: TrialObserver | None = None,
    ) -> TrialOutcome:
        """Run one trial. Raises `UnknownStablePoseError` for a stable pose the object lacks."""
        started = time.perf_counter()
        cfg, m, d, g = self.config, self.model, self.data, self._grip
        p = perturbation or Perturbation()
        world_from_obj = self.obj.stable_pose(stable_pose).transform()
        settled = self.settled_qpos(stable_pose)

        self._apply_perturbation(p)
        mujoco.mj_resetData(m, d)
        qpos = self._perturbed_qpos(settled, p)
        d.qpos[self._object.qpos : self._object.qpos + 7] = qpos
        world_from_grip = world_from_obj @ grasp.transform()
        grip_quat = quat.from_matrix(world_from_grip[:3, :3])
        grip_wxyz = quat.to_wxyz(grip_quat)
        grasp_pos = world_from_grip[:3, 3].copy()
        approach = world_from_grip[:3, 2]
        pre_pos = grasp_pos - cfg.pre_grasp_distance_m * approach
        self._place_hand(pre_pos, grip_wxyz, grasp.spread)
        mujoco.mj_forward(m, d)
        start_com, start_rot = self._object_pose()
        if observer is not None:
            observer.phase("pre-grasp", m, d)

        # The deepest hand-object contact of the approach (after each control period, with
        # the table check) and of the grip (closing, lift, shake, hold; after every
        # `GRIP_DEPTH_EVERY`-th period: a look after every one made trials 5.5 % slower,
        # 111.3 against 105.5 ms of CPU). None until that part of the trial begins.
        approach_depth: float | None = None
        grip_depth: float | None = None
        periods = 0

        def finish(
            reason: str, lift: float = 0.0, slip: tuple[float, float] = (0.0, 0.0)
        ) -> TrialOutcome:
            return TrialOutcome(
                success=reason == SUCCESS,
                reason=reason,
                lift_height_m=round(lift, 6),
                slip_m=round(slip[0], 6),
                slip_deg=round(slip[1], 4),
                contacts=self._fingers_on_object(),
                sim_seconds=round(float(d.time), 6),
                wall_seconds=round(time.perf_counter() - started, 6),
                sim_version=sim_version(),
                approach_penetration_m=_rounded(approach_depth),
                grip_penetration_m=_rounded(grip_depth),
            )

        limit = cfg.pregrasp_penetration_m
        in_table, in_object = self._hand_contact_depths(self._masks.table, self._masks.obj)
        if self._lowest_hand_point_z() < -limit or max(in_table, in_object) > limit:
            return finish(COLLISION_PREGRASP)

        k = cfg.control_steps
        step_s = m.opt.timestep * k

        def step(nstep: int = k) -> None:
            nonlocal periods, grip_depth
            if observer is not None:
                observer.chunk(m, d, nstep)
            mujoco.mj_step(m, d, nstep=nstep)
            periods += 1
            if grip_depth is not None and periods % GRIP_DEPTH_EVERY == 0:
                (depth,) = self._hand_contact_depths(self._masks.obj)
                grip_depth = max(grip_depth, depth)

        # Approach: a minimum-jerk straight line; every period checks table and object.
        approach_depth = 0.0
        n = max(1, round(cfg.approach_time_s / step_s))
        path = pre_pos + np.outer(_min_jerk(n), grasp_pos - pre_pos)
        push_deg = cfg.approach_push_deg
        for target in path:
            d.mocap_pos[g.mocap] = target
            step()
            table_depth, object_depth = self._hand_contact_depths(
                self._masks.table, self._masks.obj
            )
            approach_depth = max(approach_depth, object_depth)
            com, rot = self._object_pose()
            # Any hand-table contact ends it (the 0.1 m thick table cannot be tunnelled
            # through at approach speed, so the exact lowest-point test is not repeated).
            if (
                table_depth >= 0.0
                or np.linalg.norm(com - start_com) > cfg.approach_push_m
                or _rotation_angle_deg(start_rot, rot) > push_deg
            ):
                return finish(COLLISION_APPROACH)
        if observer is not None:
            observer.phase("approach", m, d)

        grip_depth = 0.0
        close_hand(m, d, g, cfg, step, step_s)
        if observer is not None:
            observer.phase("closed", m, d)
        closed_pos, closed_rot = self._object_in_hand()

        def slip() -> tuple[float, float]:
            pos, rot = self._object_in_hand()
            return float(np.linalg.norm(pos - closed_pos)), _rotation_angle_deg(closed_rot, rot)

        def rise() -> float:
            return float(self._object_pose()[0][2] - start_com[2])

        if not self._hand_touches_object():
            return finish(DROPPED, rise(), slip())

        # Lift, shake and hold: precomputed mocap targets, one per control period.
        targets = self._carry_targets(grasp_pos, grip_quat, seed, step_s)
        check_every = max(1, round(cfg.drop_check_s / step_s))
        needed = cfg.success_lift_fraction * cfg.lift_height_m
        marks = {
            targets.lifted: "lifted",
            targets.lifted + targets.shake // 2: "shaking",
            len(targets.pos) - 1: "held",
        }
        for i in range(len(targets.pos)):
            d.mocap_pos[g.mocap] = targets.pos[i]
            d.mocap_quat[g.mocap] = targets.quat[i]
            step()
            if observer is not None and i in marks:
                observer.phase(marks[i], m, d)
            if i >= targets.lifted and i % check_every == 0:
                if rise() < needed and not self._hand_touches_object():
                    return finish(DROPPED, rise(), slip())

        lift_m = rise()
        slip_m, slip_deg = slip()
        if lift_m < needed:
            reason = DROPPED
        elif slip_m >= cfg.slip_limit_m or slip_deg >= cfg.slip_limit_deg:
            reason = SLIPPED
        else:
            reason = SUCCESS
        return finish(reason, lift_m, (slip_m, slip_deg))

    def _perturbed_qpos(self, settled: FloatArray, p: Perturbation) -> FloatArray:
        """The settled object turned by `p.yaw_rad` about the vertical through its centre of
        mass and shifted by `p.offset_m`: still at rest on the (level, uniform) table."""
        if p.yaw_rad == 0.0 and p.offset_m == (0.0, 0.0):
            return settled
        pos, q_wxyz = settled[:3], settled[3:]
        rot = quat.to_matrix(quat.from_wxyz(q_wxyz))
        com = pos + rot @ np.asarray(self.obj.center_of_mass)
        spin = quat.from_axis_angle([0.0, 0.0, 1.0], p.yaw_rad)
        spin_r = quat.to_matrix(spin)
        new_pos = com + spin_r @ (pos - com) + np.array([p.offset_m[0], p.offset_m[1], 0.0])
        new_q = quat.multiply(spin, quat.from_wxyz(q_wxyz))
        return np.concatenate([new_pos, quat.to_wxyz(quat.normalize(new_q))])

    def _carry_targets(
        self, grasp_pos: FloatArray, grip_quat: FloatArray, seed: int, step_s: float
    ) -> _CarryPath:
        """Mocap targets, one per control period, for the lift, the shake and the hold."""
        cfg = self.config
        n_lift = max(1, round(cfg.lift_time_s / step_s))
        n_shake = max(1, round(cfg.shake_time_s / step_s))
        n_hold = max(1, round(cfg.hold_time_s / step_s))
        lift = grasp_pos + np.outer(_min_jerk(n_lift), [0.0, 0.0, cfg.lift_height_m])
        top = lift[-1]
        rng = np.random.default_rng(seed)
        azimuth = float(rng.uniform(0.0, 2 * math.pi))
        elevation = math.radians(cfg.shake_elevation_deg)
        direction = np.array(
            [
                math.cos(elevation) * math.cos(azimuth),
                math.cos(elevation) * math.sin(azimuth),
                math.sin(elevation),
            ]
        )
        axis = np.array([-math.sin(azimuth), math.cos(azimuth), 0.0])
        t = np.arange(1, n_shake + 1, dtype=np.float64) * step_s
        ramp = max(cfg.shake_ramp_s, 1e-9)
        fade = np.clip(np.minimum(t, cfg.shake_time_s - t) / ramp, 0.0, 1.0)
        window = 0.5 * (1.0 - np.cos(math.pi * fade))
        wave = window * np.sin(2 * math.pi * cfg.shake_frequency_hz * t)
        shake_pos = top + np.outer(cfg.shake_amplitude_m * wave, direction)
        turns = quat.from_axis_angle(
            np.broadcast_to(axis, (n_shake, 3)), math.radians(cfg.shake_rotation_deg) * wave
        )
        shake_quat = quat.multiply(turns, np.broadcast_to(grip_quat, (n_shake, 4)))
        pos = np.concatenate([lift, shake_pos, np.broadcast_to(top, (n_hold, 3))])
        quats = np.concatenate(
            [
                np.broadcast_to(grip_quat, (n_lift, 4)),
                shake_quat,
                np.broadcast_to(grip_quat, (n_hold, 4)),
            ]
        )
        return _CarryPath(
            pos=np.ascontiguousarray(pos),
            quat=np.ascontiguousarray(quat.to_wxyz(quats)),
            lifted=n_lift - 1,
            shake=n_shake,
        )


def close_hand(
    model: mujoco.MjModel,
    data: mujoco.MjData,
    grip: GripperIndex,
    config: TrialConfig,
    step: Callable[[], None],
    period_s: float,
) -> None:
    """Ramp the finger command over `config.close_time_s`, with the worm gear's behaviour:
    each proximal joint's lower limit follows its angle (it cannot be pushed back open), and
    it is locked at the angle where the finger stalls (still, and pushing harder than the
    distal breakaway: blocked, or at its limit). Returns once every finger is locked and
    every distal link is still, or at `config.close_timeout_s`. `step()` advances one
    control period. The caller restores `jnt_range` (`TrialRunner` does at each reset)."""
    m, d, g, cfg = model, data, grip, config
    rate = hand.TENDON_TRAVEL_RAD / cfg.close_time_s
    need = max(1, round(cfg.stall_time_s / period_s))
    periods = max(1, round(cfg.close_timeout_s / period_s))
    still = np.zeros(len(dims.FINGER_IDS), np.int64)
    distal_still = np.zeros(len(dims.FINGER_IDS), np.int64)
    locked = np.zeros(len(dims.FINGER_IDS), bool)
    ratchet = m.jnt_range[g.proximal_joints, 0].copy()
    for i in range(periods):
        d.ctrl[g.close_actuators] = min(hand.TENDON_TRAVEL_RAD, rate * (i + 1) * period_s)
        step()
        # Worm-gear ratchet: the proximal joint may advance, never be pushed back open.
        ratchet = np.maximum(ratchet, d.qpos[g.proximal_qpos])
        m.jnt_range[g.proximal_joints, 0] = ratchet
        slow = np.abs(d.qvel[g.proximal_dof]) < cfg.stall_speed_rad_s
        pushing = d.actuator_force[g.close_actuators] > dims.DISTAL_BREAKAWAY_TORQUE_NM
        still = np.where(slow & pushing & ~locked, still + 1, 0)
        for f in np.flatnonzero(still >= need):
            # Joint equality q = eq_data[0] (+ qpos0, which is 0 for the proximal hinge).
            m.eq_data[g.locks[f], 0] = d.qpos[g.proximal_qpos[f]]
            d.eq_active[g.locks[f]] = 1
            locked[f] = True
        distal_slow = np.abs(d.qvel[g.distal_dof]) < cfg.stall_speed_rad_s
        distal_still = np.where(distal_slow & locked, distal_still + 1, 0)
        if locked.all() and (distal_still >= need).all():
            return


def run_trial(
    obj: ObjectModel,
    stable_pose: int,
    grasp: Grasp,
    config: TrialConfig | None = None,
    seed: int = 0,
    perturbation: Perturbation | None = None,
) -> TrialOutcome:
    """One trial on a freshly compiled scene (use `TrialRunner` for many)."""
    return TrialRunner(obj, config).run(stable_pose, grasp, seed=seed, perturbation=perturbation)


_worker_runner: TrialRunner | None = None

_STOP_SIGNALS = {signal.SIGINT, signal.SIGTERM}


PARENT_CHECK_S = 1.0
"""How often a trial process looks whether the process that started it still lives."""


def _init_worker(obj: ObjectModel, config: TrialConfig | None) -> None:
    global _worker_runner
    # Ctrl-C and a stop sent to the whole process group (`timeout`, systemd) are for the
    # process that started these to act on: a pool worker finishes the batch in flight and
    # gives its seeding job back. Dying here instead broke the batch (BrokenProcessPool, the
    # job's attempt counted). They start with the signals blocked (`run_trials`): one sent
    # while they import is dropped.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    signal.pthread_sigmask(signal.SIG_UNBLOCK, _STOP_SIGNALS)
    # So without their parent (killed: kill -9, the OOM killer) nothing would end them: they
    # never see their task queue close, since each holds its write end too. They end
    # themselves once they are orphaned.
    parent = os.getppid()
    threading.Thread(
        target=_exit_when_orphaned, args=(parent,), name="parent-watch", daemon=True
    ).start()
    _worker_runner = TrialRunner(obj, config)


def _exit_when_orphaned(parent: int) -> None:
    while os.getppid() == parent:
        time.sleep(PARENT_CHECK_S)
    os._exit(1)


def _end_now(pool: ProcessPoolExecutor) -> None:
    """Stop `pool`'s processes without finishing their work (they ignore SIGINT and SIGTERM:
    `_init_worker`). Python 3.14 has `terminate_workers()`; 3.11 only the private map.

    The executor's own threads then see processes that died under them: its manager may
    mark futures failed that the interrupted `map` has cancelled already and die of
    `InvalidStateError` (7 of 275 interrupts on a loaded machine before this), and one still
    tearing down while the interpreter exits races its exit hook over a pipe it is closing
    (`OSError: [Errno 9]`). Both are tracebacks after the command's own last line, about a
    pool that is being thrown away: they are logged at debug level, and the manager is
    waited for (briefly) so that nothing of the pool runs on into the exit."""
    manager = getattr(pool, "_executor_manager_thread", None)
    call_queue = getattr(pool, "_call_queue", None)
    feeder = getattr(call_queue, "_thread", None)
    for thread in (manager, feeder):
        if isinstance(thread, threading.Thread):
            _ENDED_POOL_THREADS.add(thread)
    _quiet_ended_pool_threads()
    workers = list((getattr(pool, "_processes", None) or {}).values())
    pool.shutdown(wait=False, cancel_futures=True)
    for process in workers:
        process.kill()
    for process in workers:
        process.join(timeout=END_JOIN_S)
    if isinstance(manager, threading.Thread):
        manager.join(timeout=END_JOIN_S)


END_JOIN_S = 5.0
"""How long `_end_now` waits for each killed trial process, then for the executor's manager."""

_ENDED_POOL_THREADS: weakref.WeakSet[threading.Thread] = weakref.WeakSet()
"""The threads of executors `_end_now` ended: what they raise is about a pool thrown away."""


def _quiet_ended_pool_threads() -> None:
    """Route the uncaught exceptions of `_ENDED_POOL_THREADS` to the debug log; every other
    thread's go to the hook that was there before (installed once)."""
    previous = threading.excepthook
    if getattr(previous, "_hgg_ended_pools", False):
        return

    def hook(args: threading.ExceptHookArgs) -> None:
        if args.thread is not None and args.thread in _ENDED_POOL_THREADS:
            log.debug("a thread of an ended trial pool raised %r", args.exc_value)
            return
        previous(args)

    hook._hgg_ended_pools = True  # type: ignore[attr-defined]
    threading.excepthook = hook


def _worker_trial(item: tuple[int, Grasp]) -> TrialOutcome:
    if _worker_runner is None:
        raise RuntimeError("trial worker process was not initialised")
    return _worker_runner.run(item[0], item[1])


def run_trials(
    obj: ObjectModel,
    items: Sequence[tuple[int, Grasp]],
    processes: int = 1,
    progress: bool = False,
    config: TrialConfig | None = None,
) -> list[TrialOutcome]:
    """Trials of `(stable_pose, grasp)` items with seed 0, in order; over `processes` worker
    processes (spawned, each compiling the scene once) when more than one."""
    from tqdm import tqdm

    if processes <= 1 or len(items) <= 1:
        runner = TrialRunner(obj, config)
        return [
            runner.run(pose, grasp)
            for pose, grasp in tqdm(items, desc=f"trials {obj.name}", disable=not progress)
        ]
    chunk = max(1, len(items) // (processes * 8))
    pool = ProcessPoolExecutor(
        max_workers=processes,
        mp_context=get_context("spawn"),
        initializer=_init_worker,
        initargs=(obj, config),
    )
    try:
        # The processes start inside `map`; blocked signals stay blocked across their
        # fork and exec, until `_init_worker` ignores them.
        mask = signal.pthread_sigmask(signal.SIG_BLOCK, _STOP_SIGNALS)
        try:
            results = pool.map(_worker_trial, items, chunksize=chunk)
        finally:
            signal.pthread_sigmask(signal.SIG_SETMASK, mask)
        bar = tqdm(results, total=len(items), desc=f"trials {obj.name}", disable=not progress)
        outcomes = list(bar)
    except BaseException:  # Ctrl-C of a command, a broken pool: nothing more is wanted
        _end_now(pool)
        raise
    pool.shutdown(wait=True)
    return outcomes

