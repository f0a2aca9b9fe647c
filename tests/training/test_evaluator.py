"""The success evaluator: features, training, calibration, ONNX export, labelled sets from
files, the database and the simulator, and `python -m training fit-evaluator`."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import onnxruntime as ort
import pytest
import sqlalchemy as sa
import torch

from db.engine import make_engine, session_factory
from db.model_versions import active_version
from db.models import Job, ModelKind
from db.queue import add_candidates, complete_candidate
from grasp import quaternion as quat
from grasp.finger_clearance import finger_clearance_m, hull_planes, point_coefficients
from grasp.plane import signed_distance
from grasp.vector import Grasp, approach_vectors
from sim_worker.pool import fast_trial_config
from sim_worker.trial import TrialRunner
from tests.db.factories import add_box, trial_record
from tests.service.factories import pulley_model, synthetic_primitives, tiny_decoder_onnx
from tests.sim_worker.conftest import GOOD_BOX_GRASP, box_object
from training.cli import main
from training.dataset import primitives_from_arrays
from training.evaluator import (
    FEATURE_NAMES,
    GEOMETRY_FEATURE_NAMES,
    EvaluatorError,
    EvaluatorResult,
    active_uses_finger_clearance,
    default_evaluator_config,
    enqueue_due_evaluator_jobs,
    evaluator_due,
    export_evaluator,
    finger_clearance_features,
    fit_evaluator,
    fit_from_database,
    fit_platt,
    grasp_features,
    register_evaluator,
    reliability_curve,
    roc_auc,
)
from training.export import read_metadata
from training.outcomes import (
    NEAR_MISS,
    PRIMITIVE,
    SAMPLE,
    LabelledSet,
    LabelledSetError,
    labelled_from_arrays,
    labelled_from_database,
    load_labelled_csv,
    near_misses,
    outcome_count,
    plan_generation,
    simulate_plan,
    write_labelled_csv,
)

ROOT = Path(__file__).resolve().parents[2]
EVALUATORS = ROOT / "models_onnx"
TABLE = (0.0, 0.0, 1.0, 0.02)
"""The synthetic object's table: 2 cm below its origin."""


def rule_set(n: int = 1200, seed: int = 0, noise: bool = False) -> LabelledSet:
    """Random grasps above the table labelled by an easy rule: success when the approach
    points down (within 60 degrees of -normal) and the grip origin is 6-14 cm above the
    table. About one in nine succeeds: imbalanced, like real trials of random grasps.
    With `noise`, like real trials near the edge of a grasp's basin, the rule only sets the
    odds: a grasp inside succeeds with probability 0.8, one outside with 0.04."""
    rng = np.random.default_rng(seed)
    position = np.column_stack(
        [rng.uniform(-0.1, 0.1, n), rng.uniform(-0.1, 0.1, n), rng.uniform(0.0, 0.18, n)]
    )
    q = quat.random_uniform(rng, n)
    theta = rng.uniform(0.0, math.pi / 2, (n, 1))
    grasps = np.concatenate([position, q, theta], axis=1)
    planes = np.tile(TABLE, (n, 1))
    height = signed_distance(TABLE, position)
    success = (approach_vectors(q)[:, 2] < -0.5) & (height > 0.06) & (height < 0.14)
    if noise:
        success = rng.random(n) < np.where(success, 0.8, 0.04)
    origins = [SAMPLE if i % 3 else NEAR_MISS for i in range(n)]
    return labelled_from_arrays(grasps, planes, success, origins=origins, source="rule")


@pytest.fixture(scope="module")
def rule_result() -> EvaluatorResult:
    return fit_evaluator(rule_set())


@pytest.fixture(scope="module")
def noisy_result() -> EvaluatorResult:
    return fit_evaluator(rule_set(noise=True))


# ------------------------------------------------------------------------- features


def test_features_are_the_grasp_geometry_and_ignore_the_quaternion_sign() -> None:
    labelled = rule_set(50)
    g = torch.tensor(labelled.grasps, dtype=torch.float64)
    p = torch.tensor(labelled.planes, dtype=torch.float64)
    centre = torch.zeros(1, 3, dtype=torch.float64)
    f = grasp_features(g, p, centre).numpy()
    assert f.shape == (50, len(FEATURE_NAMES))
    col = {name: i for i, name in enumerate(FEATURE_NAMES)}
    approach = approach_vectors(labelled.grasps[:, 3:7])
    x_axis = quat.to_matrix(labelled.grasps[:, 3:7])[:, :, 0]
    np.testing.assert_allclose(
        f[:, col["approach_x"] : col["approach_z"] + 1], approach, atol=1e-12
    )
    np.testing.assert_allclose(f[:, col["x_axis_x"] : col["x_axis_z"] + 1], x_axis, atol=1e-12)
    height = signed_distance(TABLE, labelled.grasps[:, :3])
    np.testing.assert_allclose(f[:, col["height_m"]], height, atol=1e-12)
    np.testing.assert_allclose(
        f[:, col["pre_grasp_height_m"]], height - 0.08 * approach[:, 2], atol=1e-12
    )
    flipped = g.clone()
    flipped[:, 3:7] *= -1.0
    np.testing.assert_allclose(grasp_features(flipped, p, centre).numpy(), f, atol=1e-12)


# ------------------------------------------------------------------------- training


def test_evaluator_separates_an_easy_rule(rule_result: EvaluatorResult) -> None:
    m = rule_result.metrics
    assert m["auc"] > 0.95
    assert m["n_test"] >= 200 and m["n_train"] + m["n_val"] + m["n_test"] == 1200
    scores = rule_result.score(rule_set(400, seed=7).grasps, rule_set(400, seed=7).planes)
    fresh = rule_set(400, seed=7)
    assert roc_auc(scores, fresh.success) > 0.95  # on data it never saw
    assert np.all((scores >= 0.0) & (scores <= 1.0))


def test_calibration_improves_brier_on_the_held_out_split(noisy_result: EvaluatorResult) -> None:
    m = noisy_result.metrics
    # Balanced-class training inflates the raw scores of the rare successes; Platt scaling
    # fitted on the validation split corrects it on the untouched test split.
    assert noisy_result.calibration.method == "platt"
    assert m["brier"] < m["brier_uncalibrated"]
    assert m["log_loss"] < m["log_loss_uncalibrated"]
    assert m["brier"] < m["brier_reference"]  # better than always answering the base rate
    curve = noisy_result.reliability["calibrated"]
    assert len(curve) == 10 and sum(b["count"] for b in curve) == m["n_test"]
    assert abs(m["positive_rate_all"] - rule_set(noise=True).positive_rate) < 1e-6
    assert m["ece"] < 0.5 * m["ece_uncalibrated"]  # the reliability curve near the diagonal


def test_platt_scaling_recovers_a_known_logistic_model() -> None:
    rng = np.random.default_rng(3)
    logits = rng.normal(0.0, 3.0, 20_000)
    labels = rng.random(20_000) < 1.0 / (1.0 + np.exp(-(0.5 * logits - 1.0)))
    fit = fit_platt(logits, labels)
    assert abs(fit.slope - 0.5) < 0.03 and abs(fit.intercept + 1.0) < 0.06
    separable = fit_platt(np.array([-2.0, -1.0, 1.0, 2.0]), np.array([False, False, True, True]))
    assert math.isfinite(separable.slope) and separable.slope < 10.0  # smoothed targets


def test_reliability_curve_and_auc_on_known_values() -> None:
    scores = np.array([0.05, 0.15, 0.15, 0.95, 0.95, 1.0])
    labels = np.array([False, False, True, True, True, False])
    curve = reliability_curve(scores, labels, bins=10)
    assert curve[1] == {
        "low": 0.1,
        "high": 0.2,
        "count": 2,
        "mean_score": 0.15,
        "success_rate": 0.5,
    }
    assert curve[9]["count"] == 3 and curve[5]["count"] == 0 and curve[5]["mean_score"] is None
    assert roc_auc(np.array([0.1, 0.4, 0.35, 0.8]), np.array([0, 0, 1, 1], bool)) == 0.75


def test_same_data_and_seed_give_the_same_evaluator() -> None:
    labelled = rule_set(400, seed=2)
    config = replace(default_evaluator_config(), max_epochs=40, seed=5)
    a, b = fit_evaluator(labelled, config), fit_evaluator(labelled, config)
    np.testing.assert_array_equal(
        a.score(labelled.grasps, labelled.planes), b.score(labelled.grasps, labelled.planes)
    )


def test_the_fit_reports_its_epochs_for_a_job_s_progress() -> None:
    """A refined retrain's critic fit (about 28 s) showed no progress at all."""
    config = replace(default_evaluator_config(), max_epochs=40, seed=5)
    seen: list[tuple[int, int]] = []
    result = fit_evaluator(rule_set(400, seed=2), config, on_epoch=lambda d, t: seen.append((d, t)))
    members = result.args.members
    total = members * config.max_epochs
    assert {t for _, t in seen} == {total}
    done = [d for d, _ in seen]
    assert done == sorted(done) and len(done) >= members
    assert done[-1] > (members - 1) * config.max_epochs  # the last member reported too


def test_too_few_successes_are_refused_with_the_counts() -> None:
    labelled = rule_set(300)
    few = labelled_from_arrays(
        labelled.grasps, labelled.planes, np.arange(300) < 4, source="few.csv"
    )
    with pytest.raises(EvaluatorError, match="4 successes and 296 failures"):
        fit_evaluator(few)
    with pytest.raises(EvaluatorError, match="at least 60"):
        fit_evaluator(labelled.subset(np.arange(30)))


# --------------------------------------------------------------------------- export


def test_onnx_export_matches_torch_and_documents_itself(
    rule_result: EvaluatorResult, tmp_path: Path
) -> None:
    exported = export_evaluator(rule_result, tmp_path / "thing.evaluator.onnx", "thing")
    session = ort.InferenceSession(str(exported.path), providers=["CPUExecutionProvider"])
    assert [(i.name, i.shape) for i in session.get_inputs()] == [
        ("grasp", ["N", 8]),
        ("plane", ["N", 4]),
    ]
    assert [(o.name, o.shape) for o in session.get_outputs()] == [("score", ["N"])]
    for n in (1, 1000):
        fresh = rule_set(n, seed=11)
        g, p = fresh.grasps.astype(np.float32), fresh.planes.astype(np.float32)
        (got,) = session.run(["score"], {"grasp": g, "plane": p})
        assert got.shape == (n,) and np.all((got >= 0.0) & (got <= 1.0))
        expected = rule_result.score(g.astype(np.float64), p.astype(np.float64))
        np.testing.assert_allclose(np.asarray(got, np.float64), expected, atol=1e-5, rtol=0)

    meta = read_metadata(exported.path)
    assert meta["kind"] == "evaluator" and meta["object_id"] == "thing"
    assert json.loads(meta["metrics"])["auc"] == rule_result.metrics["auc"]
    assert json.loads(meta["features"]) == list(FEATURE_NAMES)
    card = json.loads((tmp_path / "thing.evaluator.json").read_text())
    assert card["model_version"] == meta["model_version"] and card["onnx_sha256"] == exported.sha256
    for name in ("brier", "brier_uncalibrated", "auc", "positive_rate", "ece"):
        assert isinstance(card["metrics"][name], float)
    bins = card["reliability"]["calibrated"]
    assert len(bins) == 10 and {"low", "high", "count", "mean_score", "success_rate"} <= set(
        bins[0]
    )
    assert card["gates"]["passed"] is True
    assert card["data"]["all"]["by_origin"]["near_miss"]["trials"] == 400


def wall_set(n: int = 1500, seed: int = 0) -> tuple[LabelledSet, tuple[np.ndarray, ...]]:
    """Downward grasps over a thin wall (a 12 mm plate standing on the table), labelled by
    where the fingers are: success when no finger edge is more than 2 mm inside the wall,
    as when a finger that lands on the wall pushes the part away. Hulls: the wall."""
    rng = np.random.default_rng(seed)
    wall = np.array([(x, y, z) for x in (-0.006, 0.006) for y in (-0.08, 0.08)
                     for z in (-0.02, 0.1)])  # fmt: skip
    position = np.column_stack(
        [rng.uniform(-0.08, 0.08, n), rng.uniform(-0.05, 0.05, n), rng.uniform(0.1, 0.16, n)]
    )
    # Approach straight down, turned about the vertical by any angle.
    yaw = rng.uniform(0.0, 2 * math.pi, n)
    q = np.column_stack([np.cos(yaw / 2), np.sin(yaw / 2), np.zeros(n), np.zeros(n)])
    theta = rng.choice([0.0, math.pi / 6, math.pi / 4, math.pi / 2], size=(n, 1))
    grasps = np.concatenate([position, q, theta], axis=1)
    clearance = finger_clearance_m(grasps, hull_planes([wall])).min(axis=1)
    success = clearance > -0.002
    labelled = labelled_from_arrays(
        grasps, np.tile(TABLE, (n, 1)), success, origins=[SAMPLE] * n, source="wall"
    )
    return labelled, (wall,)


def test_the_fingers_clearance_to_the_part_is_learnt_from_its_hulls(tmp_path: Path) -> None:
    labelled, hulls = wall_set()
    config = replace(default_evaluator_config(), max_epochs=150)
    plain = fit_evaluator(labelled, replace(config, finger_clearance=False), hulls=hulls)
    aware = fit_evaluator(labelled, config, hulls=hulls)
    assert not plain.args.finger_clearance and aware.args.finger_clearance
    # Where the fingers land relative to a thin wall is a sharp function of the pose that
    # the plain features do not spell out; the clearances do.
    assert aware.metrics["auc"] > 0.97
    assert aware.metrics["auc"] > plain.metrics["auc"] + 0.03
    # The graph's clearances are grasp.finger_clearance's, and its ONNX export agrees.
    fresh, _ = wall_set(300, seed=3)
    g = torch.tensor(fresh.grasps, dtype=torch.float32)
    p = torch.tensor(fresh.planes, dtype=torch.float32)
    net = aware.model.net
    with torch.no_grad():
        raw = net.raw_features(g, p).numpy()
    expected = finger_clearance_m(fresh.grasps, hull_planes(hulls))
    np.testing.assert_allclose(raw[:, len(FEATURE_NAMES) : -1], expected, atol=1e-6)
    np.testing.assert_allclose(raw[:, -1], expected.min(axis=1), atol=1e-6)
    exported = export_evaluator(aware, tmp_path / "wall.evaluator.onnx", "wall")
    meta = read_metadata(exported.path)
    assert json.loads(meta["features"]) == [*FEATURE_NAMES, *GEOMETRY_FEATURE_NAMES]
    session = ort.InferenceSession(str(exported.path), providers=["CPUExecutionProvider"])
    feeds = {"grasp": fresh.grasps.astype(np.float32), "plane": fresh.planes.astype(np.float32)}
    (got,) = session.run(["score"], feeds)
    np.testing.assert_allclose(got, aware.score(fresh.grasps, fresh.planes), atol=1e-5)


@pytest.mark.parametrize("name", ["pulley", "cinder_block"])
def test_finger_clearances_differentiate_through_the_deciding_plane(name: str) -> None:
    """The clearance is `min over hulls of max over faces`; torch takes it through the plane
    that decides each point, found block by block without gradient. Same values and the same
    gradient as the max and min over every plane (float64, so no rounding hides a wrong
    plane), for many blocks (the pulley's 24 hulls) and for one (the cinder block's 5)."""
    from grasp.objects import TRIALS_DIR, load_asset

    obj = load_asset(name)
    planes = torch.tensor(hull_planes(obj.hulls), dtype=torch.float64)
    points = torch.tensor(np.stack(point_coefficients()), dtype=torch.float64)
    trials = load_labelled_csv(TRIALS_DIR / f"{name}.csv")
    rows = trials.grasps[::7][:300]  # grasps on and around the part: every kind of contact
    grasp = torch.tensor(rows, dtype=torch.float64, requires_grad=True)
    reference = torch.tensor(rows, dtype=torch.float64, requires_grad=True)
    weights = torch.linspace(0.5, 2.0, 4, dtype=torch.float64)

    got = finger_clearance_features(grasp, planes, points)
    (got * weights).sum().backward()

    from training import evaluator

    world = evaluator._finger_world_points(reference, points)
    h, f = planes.shape[0], planes.shape[1]
    signed = world @ planes[:, :, 0:3].reshape(h * f, 3).T + planes[:, :, 3].reshape(1, 1, -1)
    # Where two planes tie, max and min (like argmax and argmin) pass the gradient to the
    # first of them, as the deciding-plane search does (amax / amin would share it out).
    per_point = signed.reshape(-1, points.shape[1], h, f).max(dim=3).values.min(dim=2).values
    per_finger = per_point.reshape(-1, 3, per_point.shape[1] // 3).amin(dim=2)
    per_finger = per_finger.clamp_max(evaluator.CLEARANCE_CAP_M)
    expected = torch.cat([per_finger, per_finger.amin(dim=1, keepdim=True)], dim=1)
    (expected * weights).sum().backward()

    torch.testing.assert_close(got, expected, rtol=0, atol=1e-12)
    numpy_values = finger_clearance_m(rows, planes.numpy())
    np.testing.assert_allclose(got[:, :3].detach().numpy(), numpy_values, atol=1e-12)
    assert reference.grad is not None and grasp.grad is not None
    assert float(reference.grad.abs().sum()) > 0.0  # the grasps do move the clearances
    # Where two points of a finger (or two fingers) are equally close, amin shares the
    # gradient out, and which share a last-bit rounding leaves is either's right answer:
    # the gradients are compared where every minimum is unique.
    values = np.sort(per_point.detach().numpy().reshape(len(rows), 3, -1), axis=2)
    unique = (values[:, :, 1] - values[:, :, 0] > 1e-9).all(axis=1)
    fingers = np.sort(expected[:, :3].detach().numpy(), axis=1)
    unique &= fingers[:, 1] - fingers[:, 0] > 1e-9
    assert unique.mean() > 0.5, unique.mean()
    torch.testing.assert_close(grasp.grad[unique], reference.grad[unique], rtol=0, atol=1e-9)


# ---------------------------------------------------------------------- labelled sets


def test_trials_csv_round_trips_and_bad_lines_are_named(tmp_path: Path) -> None:
    labelled = rule_set(40)
    path = tmp_path / "trials.csv"
    write_labelled_csv(path, labelled)
    again = load_labelled_csv(path)
    assert again.sha256 == labelled.sha256 and again.origins == labelled.origins
    lines = path.read_text().splitlines()
    lines[3] = lines[3].replace(",sample,", ",guess,")
    lines[5] = lines[5].rsplit(",", 2)[0] + ",maybe,success"
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(LabelledSetError, match="line 6: success must be 0 or 1"):
        load_labelled_csv(path)


def test_near_misses_stay_near_their_primitive() -> None:
    base = rule_set(20).grasps
    moved, parent = near_misses(base, 400, seed=1)
    assert moved.shape == (400, 8) and np.array_equal(parent, np.arange(400) % 20)
    offset = np.linalg.norm(moved[:, :3] - base[parent, :3], axis=1)
    turn = np.degrees(quat.angle_between(moved[:, 3:7], base[parent, 3:7]))
    spread = np.degrees(np.abs(moved[:, 7] - base[parent, 7]))
    changed = (offset > 1e-9) | (turn > 1e-6) | (spread > 1e-6)
    assert changed.all()  # every near-miss differs from its primitive
    assert offset.max() <= 0.03 + 1e-9 and turn.max() <= 30.0 + 1e-6
    assert np.any((offset >= 0.01) & (turn < 1e-6))  # moved only, by 1-3 cm
    assert np.any((turn >= 5.0) & (offset < 1e-9))  # turned only, by 5-30 degrees
    assert np.all((moved[:, 7] >= 0.0) & (moved[:, 7] <= math.pi / 2))


def test_plan_mixes_primitives_decoder_samples_and_near_misses() -> None:
    pulley = pulley_model()
    planes = [p.plane for p in pulley.stable_poses]
    rows, poses, types = synthetic_primitives(planes, per_plane=20)
    primitives = primitives_from_arrays(rows, poses, types)
    decoder = tiny_decoder_onnx("pulley", planes)
    plan = plan_generation(pulley, primitives, 200, decoder=decoder, sample_share=0.5, seed=0)
    counts = {o: plan.origins.count(o) for o in (PRIMITIVE, SAMPLE, NEAR_MISS)}
    assert counts[PRIMITIVE] == 40
    assert counts[SAMPLE] == 80  # the decoder's grasps clear these tables
    assert 60 <= counts[NEAR_MISS] <= 80  # near-misses through the table are left out
    assert set(plan.stable_poses.tolist()) == {0, 1}
    for pose in (0, 1):  # each grasp carries its stable pose's plane
        np.testing.assert_allclose(
            plan.planes[plan.stable_poses == pose],
            [planes[pose]] * int((plan.stable_poses == pose).sum()),
            atol=1e-12,
        )
    no_decoder = plan_generation(pulley, primitives, 200)
    assert SAMPLE not in no_decoder.origins and len(no_decoder) >= 180
    small = plan_generation(pulley, primitives, 10, decoder=decoder)  # the budget holds
    assert len(small) == 10 and set(small.stable_poses.tolist()) == {0, 1}


def test_simulated_labels_are_the_trial_outcomes() -> None:
    box = box_object()
    good = Grasp.parse(GOOD_BOX_GRASP).as_vector()
    plane = box.stable_pose(0).plane
    rows = np.array([[*good, *plane]] * 20)
    rows[:, 2] += np.linspace(0.0, 0.01, 20)  # 20 variants, up to 1 cm higher
    primitives = primitives_from_arrays(rows, [0] * 20, ["top"] * 20)
    plan = plan_generation(box, primitives, 28, seed=3)
    config = fast_trial_config()
    labelled = simulate_plan(box, plan, processes=1, config=config)
    assert len(labelled) == len(plan) and labelled.origins == plan.origins
    runner = TrialRunner(box, config)
    for i in (0, 25):
        outcome = runner.run(0, Grasp.from_vector(labelled.grasps[i]))
        assert labelled.success[i] == outcome.success and labelled.reasons[i] == outcome.reason
    assert labelled.success[:20].mean() >= 0.9  # the primitives hold the box


# --------------------------------------------------------------------------- database


def box_with_outcomes(session: Any, labelled: Any) -> None:
    """The box, and `labelled`'s grasps as its sampled candidates with their full-profile
    outcomes (successes as labelled)."""
    add_box(session, "box")
    rows = np.concatenate([labelled.grasps, labelled.planes], axis=1)
    n = rows.shape[0]
    ids = add_candidates(session, "box", rows, origin="sample", stable_poses=[0] * n)
    for i, cid in enumerate(ids):
        record = {**trial_record(bool(labelled.success[i])), "trial_profile": "full"}
        complete_candidate(session, cid, "w", record)


def test_two_idle_trainers_queue_one_refit(
    fresh_database_url: Callable[[str], str], monkeypatch: pytest.MonkeyPatch
) -> None:
    """Postgres: two trainers looking for due refits at once each found none waiting and
    queued one (two fits of the same outcomes). Both are held here after that look (SQLite
    serialises the whole transaction, so the race is Postgres's)."""
    import training.evaluator as evaluator_module

    engine = make_engine(fresh_database_url("postgres"))
    sessions = session_factory(engine)
    with sessions.begin() as session:
        box_with_outcomes(session, rule_set(20))
    both_looked = threading.Barrier(2, timeout=20)
    real_due = evaluator_module.evaluator_due

    def due_once_both_have_looked(session: Any, object_id: str, *, min_new: int) -> bool:
        both_looked.wait()
        return real_due(session, object_id, min_new=min_new)

    monkeypatch.setattr(evaluator_module, "evaluator_due", due_once_both_have_looked)

    def trainer(_: int) -> list[str]:
        with sessions.begin() as session:
            return enqueue_due_evaluator_jobs(session, min_new=10)

    try:
        with ThreadPoolExecutor(2) as pool:
            queued = sorted(pool.map(trainer, range(2)))
        assert queued == [[], ["box"]]
        with sessions() as session:
            kinds = session.scalars(sa.select(Job.kind).where(Job.object_id == "box")).all()
            assert kinds == ["fit_evaluator"]
    finally:
        engine.dispose()


def test_database_outcomes_feed_the_evaluator_and_its_versions(database_url: str) -> None:
    engine = make_engine(database_url)
    sessions = session_factory(engine)
    labelled = rule_set(300)
    rows = np.concatenate([labelled.grasps, labelled.planes], axis=1)
    try:
        with sessions.begin() as session:
            add_box(session, "box")
            ids = add_candidates(session, "box", rows, origin="sample", stable_poses=[0] * 300)
            for i, cid in enumerate(ids):
                record = {**trial_record(bool(labelled.success[i])), "trial_profile": "full"}
                if i % 10 == 9:
                    record["trial_profile"] = "fast"  # tests' profile: never trains
                complete_candidate(session, cid, "w", record)
            ids2 = add_candidates(session, "box", rows[:5], origin="seed", stable_poses=[0] * 5)
        with sessions() as session:
            stored = labelled_from_database(session, "box")
            assert len(stored) == 270 and outcome_count(session, "box") == 270
            keep = np.arange(300) % 10 != 9
            np.testing.assert_array_equal(stored.success, labelled.success[keep])
            np.testing.assert_allclose(stored.grasps, labelled.grasps[keep], atol=1e-12)
            assert set(stored.origins) == {"sample"}  # pending candidates have no label yet
            assert evaluator_due(session, "box", min_new=200)
            assert not evaluator_due(session, "box", min_new=271)
        with sessions.begin() as session:
            assert enqueue_due_evaluator_jobs(session, min_new=200) == ["box"]
            assert enqueue_due_evaluator_jobs(session, min_new=200) == []  # one is pending

        with sessions() as session:
            plain = replace(default_evaluator_config(), finger_clearance=False)
            fit = fit_from_database(session, "box", plain)
        assert fit.outcome_count == 270 and fit.result.metrics["n_test"] >= 50
        assert fit.bundled_trials == 0 and fit.metrics["bundled_trials"] == 0  # not an asset
        assert read_metadata(fit.onnx)["model_version"] == "1"
        assert not fit.result.args.finger_clearance
        with sessions.begin() as session:
            row = register_evaluator(
                session, "box", fit.onnx, fit.metrics, outcome_count=fit.outcome_count
            )
            assert row.kind == ModelKind.EVALUATOR and row.version == 1
            assert row.metrics["outcome_count"] == 270 and len(row.metrics["reliability"]) == 10
            weak = {**fit.metrics, "auc": 0.55}  # a version that ranks barely above chance
            refused = register_evaluator(session, "box", fit.onnx, weak, outcome_count=270)
            assert row.active and row.notes.startswith("activated")
            assert refused.version == 2 and not refused.active
            assert "auc 0.55 < 0.7" in refused.notes
        with sessions() as session:
            # A refit keeps the active version's features (the default would add the finger
            # clearances to the box's hulls): an automatic refit never changes the cost.
            refit = fit_from_database(session, "box")
            assert not refit.result.args.finger_clearance
            assert active_uses_finger_clearance(EVALUATORS / "cinder_block.evaluator.onnx")
        with sessions.begin() as session:
            assert not evaluator_due(session, "box", min_new=5)
            for cid in ids2:
                complete_candidate(session, cid, "w", trial_record(True))
        with sessions() as session:
            assert evaluator_due(session, "box", min_new=5)
            assert labelled_from_database(session, "box").origins[-5:] == ("seed",) * 5
    finally:
        engine.dispose()


def test_a_demo_object_refits_on_its_bundled_trials_and_its_outcomes(
    database_url: str, tmp_path: Path
) -> None:
    """A refit of an unchanged demo object starts from the trials its shipped evaluator was
    fit on (here a slice of them, for time), then adds what the sim workers stored; the
    same object changed, or an uploaded one, learns from its outcomes alone."""
    from db.models import ObjectRecord, ObjectSource
    from grasp.objects import TRIALS_DIR, load_asset

    bundled = load_labelled_csv(TRIALS_DIR / "pulley.csv")
    write_labelled_csv(tmp_path / "pulley.csv", bundled.subset(np.arange(0, 800, 2)))
    stored = bundled.subset(np.arange(1, 241, 2))
    engine = make_engine(database_url)
    sessions = session_factory(engine)
    pulley = load_asset("pulley")
    try:
        with sessions.begin() as session:
            session.add(ObjectRecord.from_model(pulley, source=ObjectSource.ASSET))
            rows = np.concatenate([stored.grasps, stored.planes], axis=1)
            poses = stored.stable_poses.tolist()
            ids = add_candidates(session, "pulley", rows, origin="sample", stable_poses=poses)
            for cid, ok in zip(ids, stored.success.tolist(), strict=True):
                complete_candidate(session, cid, "w", {**trial_record(ok), "trial_profile": "full"})
        plain = replace(default_evaluator_config(), finger_clearance=False)
        with sessions() as session:
            fit = fit_from_database(session, "pulley", plain, trials_dir=tmp_path)
            alone = fit_from_database(session, "pulley", plain, trials_dir=tmp_path / "none")
        assert fit.bundled_trials == 400 and fit.metrics["bundled_trials"] == 400
        assert fit.outcome_count == 120 and fit.metrics["data"]["trials"] == 520
        assert fit.metrics["data"]["successes"] == int(
            bundled.success[0:800:2].sum() + stored.success.sum()
        )
        assert alone.bundled_trials == 0 and alone.metrics["data"]["trials"] == 120
        with sessions.begin() as session:  # the same name, other stable poses: not the asset
            record = session.get(ObjectRecord, "pulley")
            assert record is not None
            meta = record.metadata_json
            record.metadata_json = {**meta, "stable_poses": meta["stable_poses"][:1]}
        with sessions() as session:
            changed = fit_from_database(session, "pulley", plain, trials_dir=tmp_path)
        assert changed.bundled_trials == 0 and changed.metrics["data"]["trials"] == 120
    finally:
        engine.dispose()


def test_the_trainer_queues_a_refit_and_serves_the_evaluator_it_fits(database_url: str) -> None:
    from db.models import Job, ModelVersion
    from training.worker import Trainer, TrainerSettings

    engine = make_engine(database_url)
    sessions = session_factory(engine)
    labelled = rule_set(300)
    try:
        with sessions.begin() as session:
            box_with_outcomes(session, labelled)
        trainer = Trainer(
            TrainerSettings(
                database_url=database_url, evaluator_refit_outcomes=200, evaluator_check_s=0.01
            )
        )
        assert trainer.step() is None  # idle: it finds 300 new outcomes and queues a refit
        report = trainer.step()
        assert report is not None and report.status == "done", report
        assert report.version == 1 and report.activated and report.reasons == []
        with sessions() as session:
            job = session.scalars(sa.select(Job)).one()
            assert job.kind == "fit_evaluator" and job.status == "done"
            assert job.result is not None
            assert job.result["evaluator_version"] == 1 and job.result["outcome_count"] == 300
            assert job.result["bundled_trials"] == 0  # the box is no demo object
            row = active_version(session, "box", ModelKind.EVALUATOR)
            assert row is not None and row.version == 1 and row.metrics["outcome_count"] == 300
            assert row.training_job_id == job.id
            onnx = row.onnx
        session_ = ort.InferenceSession(onnx, providers=["CPUExecutionProvider"])
        scores = session_.run(
            ["score"],
            {
                "grasp": labelled.grasps[:64].astype(np.float32),
                "plane": labelled.planes[:64].astype(np.float32),
            },
        )[0]
        assert np.all((scores >= 0) & (scores <= 1))
        time.sleep(0.02)
        assert trainer.step() is None  # no new outcomes: nothing queued
        with sessions() as session:
            assert session.scalar(sa.select(sa.func.count()).select_from(Job)) == 1
            assert session.scalar(sa.select(sa.func.count()).select_from(ModelVersion)) == 1
        trainer.engine.dispose()
    finally:
        engine.dispose()


# -------------------------------------------------------------------------------- CLI


def _run(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "training", *args],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=300,
        check=False,
        env={k: v for k, v in os.environ.items() if k != "HGG_DATABASE_URL"},
    )


def test_fit_evaluator_command_from_a_trials_file(tmp_path: Path) -> None:
    trials = tmp_path / "trials.csv"
    write_labelled_csv(trials, rule_set(600))
    out = tmp_path / "pulley.evaluator.onnx"
    proc = _run(
        "fit-evaluator",
        "--object",
        "pulley",
        "--trials",
        str(trials),
        "--samples",
        "0",
        "--out",
        str(out),
        "--epochs",
        "60",
        "--seed",
        "1",
    )
    assert proc.returncode == 0, proc.stderr
    line = json.loads(proc.stdout.strip().splitlines()[-1])
    assert line["trials"] == 600 and line["onnx"] == str(out)
    for name in ("auc", "brier", "brier_uncalibrated", "positive_rate", "ece"):
        assert isinstance(line[name], float)
    assert line["auc"] > 0.9
    assert read_metadata(out)["kind"] == "evaluator"
    assert (tmp_path / "pulley.evaluator.json").is_file()


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--samples", "-1"], "must be >= 0"),
        (["--register"], "--register needs --database-url"),
        (["--model", "/nonexistent/decoder.onnx"], "does not exist"),
        (["--out", "model.txt"], "must end in .onnx"),
        (["--samples", "0"], "nothing to learn from"),
        (["--trials", "/nonexistent/trials.csv"], "cannot read trials"),
    ],
)
def test_fit_evaluator_bad_arguments_are_one_line_and_exit_2(
    args: list[str],
    message: str,
    capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.delenv("HGG_DATABASE_URL", raising=False)
    with pytest.raises(SystemExit) as exit_info:
        raise SystemExit(main(["fit-evaluator", "--object", "pulley", *args]))
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and message in err and "Traceback" not in err


def test_fit_evaluator_unknown_object_is_exit_2(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["fit-evaluator", "--object", "no-such-thing", "--samples", "10"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "no-such-thing" in err


def test_fit_evaluator_has_help(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exit_info:
        main(["fit-evaluator", "--help"])
    assert exit_info.value.code == 0
    assert "reliability curve" in capsys.readouterr().out


def test_fit_evaluator_command_registers_a_version_from_the_database(
    sqlite_database_url: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    engine = make_engine(sqlite_database_url)
    labelled = rule_set(400, seed=4)
    try:
        with session_factory(engine).begin() as session:
            add_box(session, "box")
            rows = np.concatenate([labelled.grasps, labelled.planes], axis=1)
            ids = add_candidates(session, "box", rows, origin="sample", stable_poses=[0] * 400)
            for cid, ok in zip(ids, labelled.success.tolist(), strict=True):
                complete_candidate(session, cid, "w", trial_record(ok))
        out = tmp_path / "box.evaluator.onnx"
        argv = ["fit-evaluator", "--object", "box", "--database-url", sqlite_database_url]
        assert main([*argv, "--register", "--out", str(out), "--epochs", "80"]) == 0
        line = json.loads(capsys.readouterr().out)
        assert line["trials"] == 400 and line["registered_version"] == 1 and line["activated"]
        with session_factory(engine)() as session:
            row = active_version(session, "box", ModelKind.EVALUATOR)
            assert row is not None and row.onnx == out.read_bytes()
            assert row.metrics["outcome_count"] == 400
        missing = ["fit-evaluator", "--object", "nothing", "--database-url", sqlite_database_url]
        assert main(missing) == 2
        assert "'nothing' is not in the database" in capsys.readouterr().err
    finally:
        engine.dispose()
