"""The trial protocol (design.md section 6): outcomes a cell engineer would trust."""

from __future__ import annotations

import dataclasses
import threading
import time
from collections import Counter
from collections.abc import Generator
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context
from typing import cast

import mujoco
import numpy as np
import pytest

from grasp import quaternion as quat
from grasp.gripper import OPEN_HAND_REACH_M
from grasp.objects import ObjectModel, load_asset
from grasp.vector import Grasp
from sim_worker.cli import DEMO_GRASPS
from sim_worker.trial import (
    _ENDED_POOL_THREADS,
    FRICTION_SCALE_RANGE,
    MASS_SCALE_RANGE,
    POSITION_OFFSET_M,
    REASONS,
    YAW_OFFSET_RAD,
    Perturbation,
    TrialOutcome,
    TrialRunner,
    _end_now,
    _quiet_ended_pool_threads,
    run_trial,
    run_trials,
)
from tests.sim_worker.conftest import DEMO_OBJECTS, GOOD_BOX_GRASP, box_object, require_asset

RANDOM_GRASPS = 100
RANDOM_SUCCESS_LIMIT = 0.30


def without_wall_time(outcome: TrialOutcome) -> dict[str, object]:
    record = outcome.to_json()
    record.pop("wall_seconds")
    return record


@pytest.fixture(scope="module")
def box_runner() -> TrialRunner:
    return TrialRunner(box_object())


def test_outcome_record_is_the_design_fields_then_penetrations(box_runner: TrialRunner) -> None:
    outcome = box_runner.run(0, Grasp.parse(GOOD_BOX_GRASP))
    assert [f.name for f in dataclasses.fields(TrialOutcome)] == [
        "success", "reason", "lift_height_m", "slip_m", "slip_deg", "contacts",
        "sim_seconds", "wall_seconds", "sim_version",
        "approach_penetration_m", "grip_penetration_m",  # measured beside them
    ]  # fmt: skip
    assert outcome.reason in REASONS
    assert outcome.sim_version.startswith(f"mujoco-{mujoco.__version__}+trial-")
    assert TrialOutcome.from_json(outcome.to_json()) == outcome
    older = {k: v for k, v in outcome.to_json().items() if not k.endswith("_penetration_m")}
    assert TrialOutcome.from_json(older).grip_penetration_m is None  # stored before them


def test_good_grasp_lifts_the_box(box_runner: TrialRunner) -> None:
    outcome = box_runner.run(0, Grasp.parse(GOOD_BOX_GRASP))
    assert outcome.success and outcome.reason == "success"
    assert outcome.lift_height_m > 0.8 * 0.15
    assert outcome.slip_m < 0.03 and outcome.slip_deg < 15.0
    assert outcome.contacts == 3
    assert outcome.sim_seconds > 2.5  # approach, close, lift, shake and hold all ran
    # The top-down approach meets nothing; the closed pads press into the box (MuJoCo's
    # soft contacts), by millimetres.
    assert outcome.approach_penetration_m == 0.0
    assert outcome.grip_penetration_m is not None and 0.0 < outcome.grip_penetration_m < 0.01


def test_palm_below_the_table_is_a_pregrasp_collision(box_runner: TrialRunner) -> None:
    # Approach upwards from under the table: the whole hand is inside or below it.
    below = Grasp.parse("0,0,-0.12,0,0,0,1,0")
    outcome = box_runner.run(0, below)
    assert not outcome.success
    assert outcome.reason == "collision_pregrasp"
    assert outcome.sim_seconds == 0.0
    assert (outcome.approach_penetration_m, outcome.grip_penetration_m) == (None, None)


def test_fingers_inside_the_object_at_pregrasp_collide(box_runner: TrialRunner) -> None:
    # Side approach at the box's centre: 80 mm back, the open fingertips are still in it.
    side = Grasp.from_pose([0, 0, 0], quat.from_two_vectors([0, 0, 1], [1, 0, 0]), 0.0)
    assert box_runner.run(0, side).reason == "collision_pregrasp"


def test_approach_into_the_table_is_an_approach_collision(box_runner: TrialRunner) -> None:
    # The good top-down grasp 30 mm lower: clear at pre-grasp, fingertips hit the table.
    low = Grasp.parse("0,0,0.015,1,0,0,0,0")
    assert box_runner.run(0, low).reason == "collision_approach"


def test_grasp_far_from_the_object_drops(box_runner: TrialRunner) -> None:
    far = Grasp.parse("0.2,0,0.045,1,0,0,0,0")
    outcome = box_runner.run(0, far)
    assert outcome.reason == "dropped"
    assert outcome.contacts == 0
    assert (outcome.approach_penetration_m, outcome.grip_penetration_m) == (0.0, 0.0)
    assert abs(outcome.lift_height_m) < 0.005


def test_heavy_slippery_object_drops_where_the_normal_one_holds() -> None:
    grasp = Grasp.parse(GOOD_BOX_GRASP)
    assert run_trial(box_object(), 0, grasp).success
    # 8 kg at friction 0.15: 20 N fingertips cannot hold 78 N of weight.
    heavy = run_trial(box_object(mass_kg=8.0, friction=0.15), 0, grasp)
    assert not heavy.success
    assert heavy.reason in ("dropped", "slipped")


@pytest.mark.parametrize("name", DEMO_OBJECTS)
def test_hand_written_grasp_succeeds_on_each_demo_object(name: str) -> None:
    require_asset(name)
    demo = DEMO_GRASPS[name]
    outcome = run_trial(load_asset(name), demo.stable_pose, Grasp.parse(demo.grasp))
    assert outcome.success, outcome
    assert outcome.contacts >= 2


def test_fingers_landing_on_a_part_do_not_sink_in_and_hold_it() -> None:
    """A grasp "across" the cinder block's 80 mm at spread pi/4, turned 10 deg: its
    fingertips land on the top face. With MuJoCo's default contact softness it succeeded,
    the fingers 11.2 mm deep in the concrete on the approach (the hand's weld pushing on a
    part that cannot move, the contact taking a third of the push), and it was one of the
    bundled primitives. With rigid contacts the fingers stay on top and the block stays on
    the table."""
    require_asset("cinder_block")
    on_top = Grasp.parse("-0.03,0,0.045,0.766044,0.642788,0,0,0.785398")
    outcome = run_trial(load_asset("cinder_block"), 0, on_top)
    assert not outcome.success, outcome
    assert outcome.lift_height_m < 0.01
    assert outcome.approach_penetration_m is not None
    assert outcome.approach_penetration_m < 0.003, outcome


def random_grasps_near(obj: ObjectModel, n: int, seed: int) -> list[Grasp]:
    """Positions uniform in the bounding box grown by the open hand's reach, orientations
    uniform over SO(3), spread uniform in [0, pi/2]."""
    rng = np.random.default_rng(seed)
    low = obj.vertices.min(axis=0) - OPEN_HAND_REACH_M
    high = obj.vertices.max(axis=0) + OPEN_HAND_REACH_M
    positions = rng.uniform(low, high, size=(n, 3))
    quaternions = quat.random_uniform(rng, n)
    spreads = rng.uniform(0.0, np.pi / 2, size=n)
    return [
        Grasp.from_vector(np.concatenate([p, q, [s]]))
        for p, q, s in zip(positions, quaternions, spreads, strict=True)
    ]


@pytest.mark.parametrize("name", ("test_box", *DEMO_OBJECTS))
def test_uniformly_random_grasps_rarely_succeed(name: str) -> None:
    if name == "test_box":
        obj = box_object()
    else:
        require_asset(name)
        obj = load_asset(name)
    runner = TrialRunner(obj)
    outcomes = [runner.run(0, g) for g in random_grasps_near(obj, RANDOM_GRASPS, seed=7)]
    reasons = Counter(o.reason for o in outcomes)
    assert reasons["success"] / RANDOM_GRASPS < RANDOM_SUCCESS_LIMIT, reasons
    # Not a trivial pass: a fair share of the grasps got as far as closing on the object.
    assert reasons["dropped"] + reasons["slipped"] + reasons["success"] >= 5, reasons


def test_same_inputs_give_the_same_outcome(box_runner: TrialRunner) -> None:
    grasp = Grasp.parse("0.004,-0.003,0.05,1,0,0,0,0.4")
    perturbation = Perturbation(1.1, 0.9, (0.002, -0.001), 0.02)
    first = box_runner.run(0, grasp, seed=3, perturbation=perturbation)
    box_runner.run(1, Grasp.parse(GOOD_BOX_GRASP), seed=5)  # other work in between
    again = box_runner.run(0, grasp, seed=3, perturbation=perturbation)
    fresh = TrialRunner(box_object()).run(0, grasp, seed=3, perturbation=perturbation)
    assert without_wall_time(first) == without_wall_time(again) == without_wall_time(fresh)


def test_a_perturbed_trial_leaves_no_trace_on_the_next(box_runner: TrialRunner) -> None:
    grasp = Grasp.parse(GOOD_BOX_GRASP)
    before = box_runner.run(0, grasp)
    box_runner.run(0, grasp, perturbation=Perturbation(0.5, 3.0, (0.003, 0.003), 0.03))
    assert without_wall_time(box_runner.run(0, grasp)) == without_wall_time(before)


def test_perturbations_are_seeded_and_within_their_ranges() -> None:
    draws = [Perturbation.sample(np.random.default_rng(11)) for _ in range(2)]
    assert draws[0] == draws[1]
    many = [Perturbation.sample(np.random.default_rng(s)) for s in range(50)]
    assert all(FRICTION_SCALE_RANGE[0] <= p.friction_scale <= FRICTION_SCALE_RANGE[1] for p in many)
    assert all(MASS_SCALE_RANGE[0] <= p.mass_scale <= MASS_SCALE_RANGE[1] for p in many)
    assert all(max(map(abs, p.offset_m)) <= POSITION_OFFSET_M for p in many)
    assert all(abs(p.yaw_rad) <= YAW_OFFSET_RAD for p in many)


def test_unknown_stable_pose_is_an_error(box_runner: TrialRunner) -> None:
    from grasp.objects import UnknownStablePoseError

    with pytest.raises(UnknownStablePoseError):
        box_runner.run(9, Grasp.parse(GOOD_BOX_GRASP))


def test_parallel_trials_match_serial_ones_in_order() -> None:
    obj = box_object()
    items = [
        (0, Grasp.parse(GOOD_BOX_GRASP)),
        (0, Grasp.parse("0.2,0,0.045,1,0,0,0,0")),
        (0, Grasp.parse("0,0,-0.12,0,0,0,1,0")),
    ]
    serial = run_trials(obj, items)
    parallel = run_trials(obj, items, processes=2)
    assert [without_wall_time(o) for o in parallel] == [without_wall_time(o) for o in serial]
    assert [o.reason for o in serial] == ["success", "dropped", "collision_pregrasp"]


def test_an_interrupted_pool_is_ended_with_its_manager_thread() -> None:
    """An interrupted `run_trials` kills its processes and waits for the executor's
    manager: nothing of the pool runs on into the command's exit (where its teardown raced
    the interpreter's exit hook: `OSError: [Errno 9]` after the command's last line)."""
    pool = ProcessPoolExecutor(max_workers=2, mp_context=get_context("spawn"))
    results = cast("Generator[None, None, None]", pool.map(time.sleep, [0.5] * 40))
    next(results)  # both processes up and working
    results.close()  # as a Ctrl-C in `list(results)` does: the futures left are cancelled
    manager: threading.Thread | None = vars(pool)["_executor_manager_thread"]
    workers = list(pool._processes.values())
    _end_now(pool)
    assert manager is not None and not manager.is_alive()
    assert not any(process.is_alive() for process in workers)


def test_what_an_ended_pools_threads_raise_is_kept_from_stderr(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """The threads of a pool `_end_now` ended raise about processes killed under them
    (`InvalidStateError` for the futures the interrupt cancelled: 7 of 275 interrupts on a
    loaded machine before this): a debug line, not a traceback. Any other thread's still
    reach the hook that was there before."""
    reached: list[str] = []
    monkeypatch.setattr(threading, "excepthook", lambda args: reached.append(args.thread.name))
    _quiet_ended_pool_threads()
    ended = threading.Thread(target=_fail, name="ended")
    _ENDED_POOL_THREADS.add(ended)
    other = threading.Thread(target=_fail, name="other")
    for thread in (ended, other):
        thread.start()
        thread.join()
    assert reached == ["other"]


def _fail() -> None:
    raise RuntimeError("a thread's uncaught error")
