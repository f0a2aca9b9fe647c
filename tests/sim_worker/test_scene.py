"""The compiled scene carries the object's own physics and the agreed options."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from grasp import quaternion as quat
from sim_worker import gripper as hand
from sim_worker.scene import TIMESTEP_S, build_scene
from tests.sim_worker.conftest import box_object, cylinder_object


def test_object_body_has_the_object_model_mass_properties() -> None:
    obj = cylinder_object()
    scene = build_scene(obj)
    m, body = scene.model, scene.object.body  # type: ignore[union-attr]
    assert m.body_mass[body] == pytest.approx(obj.mass_kg)
    assert m.body_ipos[body] == pytest.approx(obj.center_of_mass, abs=1e-12)
    # MuJoCo stores the principal inertia and its frame; rebuild the full tensor.
    frame = quat.to_matrix(quat.from_wxyz(m.body_iquat[body]))
    full = frame @ np.diag(m.body_inertia[body]) @ frame.T
    assert full == pytest.approx(np.asarray(obj.inertia), rel=1e-6, abs=1e-12)


def test_object_collides_through_its_hulls_with_its_own_friction() -> None:
    obj = box_object(friction=0.55)
    scene = build_scene(obj)
    m, geoms = scene.model, scene.object.geoms  # type: ignore[union-attr]
    assert len(geoms) == len(obj.hulls)
    assert np.all(m.geom_type[geoms] == mujoco.mjtGeom.mjGEOM_MESH)
    assert np.all(m.geom_friction[geoms, 0] == pytest.approx(0.55))
    pads = [i for i in range(m.ngeom) if (m.geom(i).name or "").endswith("_pad")]
    assert len(pads) == 6
    # The object's per-pair value wins over the pads' own (priority, not MuJoCo's max rule).
    assert np.all(m.geom_priority[geoms] > m.geom_priority[pads].max())
    assert np.all(m.geom_condim[pads] == 4)


def test_physics_options_and_table_top() -> None:
    m = build_scene(None).model
    assert m.opt.timestep == TIMESTEP_S
    assert m.opt.cone == mujoco.mjtCone.mjCONE_ELLIPTIC
    assert m.opt.impratio == pytest.approx(10.0)
    table = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "table")
    assert m.geom_pos[table][2] + m.geom_size[table][2] == pytest.approx(0.0)


def test_palm_and_knuckles_never_collide_with_their_finger_links() -> None:
    m = build_scene(None).model
    excluded = {int(s) for s in m.exclude_signature}

    def signature(a: str, b: str) -> int:
        ia = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, a)
        ib = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, b)
        return (min(ia, ib) << 16) + max(ia, ib)

    for f in (1, 2, 3):
        knuckle, proximal = hand.finger_body(f, "knuckle"), hand.finger_body(f, "proximal")
        assert signature(hand.HAND_BODY, proximal) in excluded
        assert signature(hand.HAND_BODY, knuckle) in excluded
        assert signature(knuckle, proximal) in excluded
