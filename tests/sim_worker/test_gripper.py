"""The gripper's mechanics in MuJoCo: geometry from grasp.gripper, straight-until-blocked
fingers, worm-gear hold under load, and spread."""

from __future__ import annotations

import math

import mujoco
import numpy as np
import pytest

from grasp import gripper as dims
from grasp.vector import Grasp
from sim_worker.scene import Obstacle, Scene, build_scene
from sim_worker.trial import TrialRunner, close_hand, default_trial_config
from tests.sim_worker.conftest import GOOD_BOX_GRASP, box_object

HAND_HEIGHT_M = 0.5
POINTING_DOWN_WXYZ = (0.0, 1.0, 0.0, 0.0)
"""Pi about x: the approach axis points down, F_grip x stays world x, y becomes -y."""


def hand_in_air(obstacles: tuple[Obstacle, ...] = (), spread: float = 0.0):
    scene = build_scene(None, obstacles)
    model, data = scene.model, mujoco.MjData(scene.model)
    g = scene.gripper
    position = (0.0, 0.0, HAND_HEIGHT_M)
    data.mocap_pos[g.mocap] = position
    data.mocap_quat[g.mocap] = POINTING_DOWN_WXYZ
    data.qpos[g.hand_qpos : g.hand_qpos + 3] = position
    data.qpos[g.hand_qpos + 3 : g.hand_qpos + 7] = POINTING_DOWN_WXYZ
    data.qpos[g.spread_qpos] = spread
    data.ctrl[g.spread_actuator] = spread
    mujoco.mj_forward(model, data)
    return scene, model, data


def close_recording(scene: Scene, model, data) -> tuple[np.ndarray, np.ndarray]:
    """Run the trial's closing on a hand; proximal and distal angles (deg) per period."""
    config = default_trial_config()
    g = scene.gripper
    prox, dist = [], []

    def step() -> None:
        mujoco.mj_step(model, data, nstep=config.control_steps)
        prox.append(np.degrees(data.qpos[g.proximal_qpos]))
        dist.append(np.degrees(data.qpos[g.distal_qpos]))

    close_hand(model, data, g, config, step, model.opt.timestep * config.control_steps)
    return np.array(prox), np.array(dist)


@pytest.mark.parametrize("spread", dims.SPREAD_PRIMITIVE_VALUES_RAD)
def test_finger_joints_sit_where_grasp_gripper_says(spread: float) -> None:
    scene, model, data = hand_in_air(spread=spread)
    hand = scene.gripper.hand_body
    rot = data.xmat[hand].reshape(3, 3)
    for base in dims.finger_bases(spread):
        body = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, f"f{base.finger}_proximal")
        in_grip = rot.T @ (data.xpos[body] - data.xpos[hand])
        assert in_grip == pytest.approx(base.position, abs=1e-9)
        # The proximal hinge closes the link towards `closing`: a small positive angle moves
        # the link's far end that way.
        axis = rot.T @ data.xaxis[model.body_jntadr[body]]
        tip_motion = np.cross(axis, [0.0, 0.0, 1.0])
        assert tip_motion == pytest.approx(base.closing, abs=1e-9)


def test_palm_surface_and_grip_site_follow_the_frame_convention() -> None:
    scene, model, data = hand_in_air()
    palm = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, "palm")
    hand = scene.gripper.hand_body
    front = model.geom_pos[palm][2] + model.geom_size[palm][1]
    assert front == pytest.approx(-dims.GRIP_FRAME_OFFSET_M)
    assert model.geom_size[palm][0] == pytest.approx(dims.PALM_RADIUS_M)
    assert data.site_xpos[scene.gripper.grip_site] == pytest.approx(data.xpos[hand])
    assert mujoco.mj_getTotalmass(model) == pytest.approx(dims.HAND_MASS_KG)


def test_free_finger_closes_with_its_distal_link_straight() -> None:
    scene, model, data = hand_in_air()
    prox, dist = close_recording(scene, model, data)
    closed_deg = math.degrees(dims.PROXIMAL_RANGE_RAD[1]) - 1.0
    reached = np.argmax(np.all(prox >= closed_deg, axis=1))
    assert np.all(prox[reached] >= closed_deg), "the free fingers never reached their range"
    assert np.all(dist[: reached + 1] < 2.0)
    # Only then, with the proximal joint at its limit, does the distal link curl.
    assert np.all(dist[-1] > 30.0)


def test_blocked_proximal_link_makes_the_distal_link_curl() -> None:
    # A small box in finger 3's path (finger 3 hangs at x = -0.05 and closes towards +x),
    # narrow in y so that fingers 1 and 2 (|y| >= 13 mm) pass it.
    block = Obstacle("block", (-0.02, 0.0, HAND_HEIGHT_M + 0.015), (0.01, 0.008, 0.01))
    scene, model, data = hand_in_air((block,))
    prox, dist = close_recording(scene, model, data)
    finger3 = dims.FINGER_IDS.index(3)
    assert prox[-1, finger3] < 45.0
    assert dist[-1, finger3] > 10.0
    free = [dims.FINGER_IDS.index(f) for f in (1, 2)]
    assert np.all(prox[-1, free] > math.degrees(dims.PROXIMAL_RANGE_RAD[1]) - 1.0)


class _PullOnObject:
    """After the lift, pull the object away from the palm; optionally release the worm gear
    (lock and ratchet) at the same moment, to show what holds the fingers."""

    def __init__(self, runner: TrialRunner, force_n: float, release: bool) -> None:
        self.runner, self.force_n, self.release = runner, force_n, release
        self.angles: dict[str, np.ndarray] = {}

    def phase(self, name: str, model: mujoco.MjModel, data: mujoco.MjData) -> None:
        g = self.runner.scene.gripper
        self.angles[name] = np.degrees(data.qpos[g.proximal_qpos]).copy()
        if name == "lifted":
            body = self.runner.scene.object.body  # type: ignore[union-attr]
            data.xfrc_applied[body, :3] = (0.0, 0.0, -self.force_n)
            if self.release:
                data.eq_active[g.locks] = 0
                model.jnt_range[g.proximal_joints, 0] = dims.PROXIMAL_RANGE_RAD[0]

    def chunk(self, model: mujoco.MjModel, data: mujoco.MjData, nstep: int) -> None:
        return None


def test_closed_fingers_do_not_open_under_load() -> None:
    obj = box_object()
    runner = TrialRunner(obj)
    weight_n = obj.mass_kg * 9.81
    held = _PullOnObject(runner, force_n=8 * weight_n, release=False)
    outcome = runner.run(0, Grasp.parse(GOOD_BOX_GRASP), observer=held)
    assert outcome.success, outcome
    closed = held.angles["closed"]
    assert np.all(closed > 3.0), "the proximal links should rest on the box, not at 0"
    assert np.abs(held.angles["held"] - closed).max() < 0.5
    # The same pull with the worm gear released backdrives the fingers open (by 1.4-1.9 deg
    # on rigid contacts, enough for the box to slide out) and the box falls.
    loose = _PullOnObject(runner, force_n=8 * weight_n, release=True)
    released = runner.run(0, Grasp.parse(GOOD_BOX_GRASP), observer=loose)
    assert released.reason == "dropped", released
    last = loose.angles.get("held", loose.angles.get("shaking"))
    if last is None:  # ended at the first drop check: look at the state it ended in
        last = np.degrees(runner.data.qpos[runner.scene.gripper.proximal_qpos])
    assert np.abs(last - loose.angles["closed"]).max() > 1.0


@pytest.mark.parametrize("spread", dims.SPREAD_PRIMITIVE_VALUES_RAD)
def test_spread_actuator_reaches_the_primitive_values(spread: float) -> None:
    scene, model, data = hand_in_air(spread=0.0)
    g = scene.gripper
    data.ctrl[g.spread_actuator] = spread
    mujoco.mj_step(model, data, nstep=round(1.0 / model.opt.timestep))
    assert data.qpos[g.spread_qpos] == pytest.approx([spread, spread], abs=0.01)
