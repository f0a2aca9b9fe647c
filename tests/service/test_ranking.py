"""Ranking sampled grasps: best first, diverse, `min_score`, the unranked fallback, and the
sampler ranking with a real exported evaluator."""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
import pytest

from grasp import quaternion as quat
from service.ranking import (
    AGREEMENT,
    NEAR_BLOCK_ENTRIES,
    ServedEvaluator,
    check_evaluator,
    evaluator_scorer,
    rank,
    select,
    serving_scorer,
)
from service.registry import load_decoder, session_options, stable_planes
from service.sampler import TablePlane, default_sampler_config, sample
from tests.service.factories import pulley_model, pulley_planes, tiny_decoder_onnx
from training.evaluator import default_evaluator_config, export_evaluator, fit_evaluator
from training.outcomes import labelled_from_arrays

EVALUATOR_ONNX = Path(__file__).resolve().parents[2] / "models_onnx" / "pulley.evaluator.onnx"

DOWN = quat.from_axis_angle([1.0, 0.0, 0.0], math.pi)
"""Approach straight down (-z of F_obj)."""


def grasp(
    x: float, y: float = 0.0, z: float = 0.1, q: np.ndarray = DOWN, spread: float = 0.0
) -> np.ndarray:
    return np.array([x, y, z, *quat.canonical(q), spread])


def clusters() -> tuple[np.ndarray, np.ndarray]:
    """Nine grasps in three tight clusters (1-3 mm apart inside a cluster, 5 cm between
    clusters); cluster A holds the five best scores, then B, then C."""
    rows, scores = [], []
    for centre, base in ((0.0, 0.9), (0.05, 0.6), (0.10, 0.3)):
        for k in range(3):
            rows.append(grasp(centre + 0.001 * k))
            scores.append(base - 0.01 * k)
    rows += [grasp(0.003), grasp(0.002, 0.001)]  # two more near-copies of A's best
    scores += [0.88, 0.87]
    return np.array(rows), np.array(scores)


def test_best_n_are_distinct_grasps_not_copies_of_the_best() -> None:
    grasps, scores = clusters()
    naive = np.argsort(-scores)[:3]
    assert np.ptp(grasps[naive, 0]) < 0.005  # plain top-3: three copies of cluster A
    picked = rank(grasps, scores, 3)
    assert picked.tolist() == [0, 3, 6]  # the best of A, of B and of C, best first
    assert np.all(np.diff(scores[picked]) < 0)


def test_orientation_and_spread_make_a_grasp_distinct() -> None:
    turned = quat.multiply(quat.from_axis_angle([0.0, 0.0, 1.0], math.radians(40)), DOWN)
    grasps = np.array(
        [grasp(0.0), grasp(0.001), grasp(0.0, q=turned), grasp(0.0, spread=math.pi / 2)]
    )
    scores = np.array([0.9, 0.8, 0.7, 0.6])
    assert rank(grasps, scores, 3).tolist() == [0, 2, 3]
    # q and -q are the same rotation: a flipped sign is still a near-copy.
    flipped = grasps.copy()
    flipped[1, 3:7] *= -1.0
    assert 1 not in rank(flipped, scores, 3).tolist()


def test_near_copies_fill_up_to_n_only_after_every_distinct_grasp() -> None:
    grasps, scores = clusters()
    chosen = select(grasps, scores, 5)
    assert chosen.indices.tolist() == [0, 3, 6, 1, 2]  # distinct first, then the next best
    assert chosen.near_copies == 2
    assert "2 grasps are near-copies of better ones" in " ".join(chosen.notes(None))
    one = select(grasps, scores, 4)
    assert "1 grasp is a near-copy of a better one" in " ".join(one.notes(None))
    strict = select(grasps, scores, 5, fill=False)
    assert strict.indices.tolist() == [0, 3, 6] and strict.near_copies == 0


def test_with_spreading_the_near_copies_that_fill_are_the_best_ones_best_first() -> None:
    """The anchors' bests go first when spreading, out of rank; the fill was taken in that
    order, so it could start with a worse copy (0.88, then 0.9) and leave a better one out."""
    grasps, scores = clusters()
    groups = np.array([0, 0, 0, 1, 1, 1, 2, 2, 2, 4, 3])  # A's two extra copies: two anchors
    chosen = select(grasps, scores, 5, groups=groups, group_order=[3, 4, 2, 1, 0],
                    spread_min_score=0.2)  # fmt: skip
    # Distinct: anchor 3's best (0.87; anchor 4's is a near-copy of it), B's and C's; then
    # the best near-copies, 0.9 and 0.89.
    assert chosen.indices.tolist() == [10, 3, 6, 0, 1]
    assert chosen.near_copies == 2


def test_a_distinct_grasp_under_the_floor_comes_after_the_trusted_ones_near_copies() -> None:
    """With `distinct_min_score` 0.8, cluster A (0.9-0.87) and its near-copies fill the
    answer before B (0.6) and C (0.3) are taken; below the floor the distinct ones come
    first. Without it, B's and C's best come second and third."""
    grasps, scores = clusters()
    assert select(grasps, scores, 3).indices.tolist() == [0, 3, 6]
    floored = select(grasps, scores, 3, distinct_min_score=0.8)
    assert floored.indices.tolist() == [0, 1, 2]  # A's best, then its best near-copies
    assert (floored.near_copies, floored.below_distinct_floor) == (2, 0)
    # Five of A; then the distinct best of B and C, then B's next best.
    eight = select(grasps, scores, 8, distinct_min_score=0.8)
    assert eight.indices.tolist() == [0, 1, 2, 9, 10, 3, 6, 4]
    assert eight.below_distinct_floor == 3
    assert "3 of the grasps score below the distinct floor" in " ".join(eight.notes(None))
    # Nothing above the floor: as without it. Only distinct grasps (fill=False): as without.
    assert select(grasps, scores, 3, distinct_min_score=0.95).indices.tolist() == [0, 3, 6]
    strict = select(grasps, scores, 5, fill=False, distinct_min_score=0.8)
    assert strict.indices.tolist() == [0, 3, 6]


def test_min_score_drops_low_scores_and_says_so() -> None:
    grasps, scores = clusters()
    chosen = select(grasps, scores, 4, min_score=0.55)
    assert all(scores[i] >= 0.55 for i in chosen.indices)
    assert chosen.below_min_score == 3  # cluster C
    assert chosen.indices.tolist()[:2] == [0, 3]
    none = select(grasps, scores, 4, min_score=0.95)
    assert none.indices.size == 0
    notes = " ".join(none.notes(0.95))
    assert "11 of 11 scored candidates were below min_score 0.95" in notes
    assert "0 of 4 grasps passed" in notes


def spread_groups() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Twelve grasps 3 cm apart in four groups (anchors) of three: group 0 holds the best
    scores, group 3 scores below 0.5 only."""
    grasps = np.array([grasp(0.03 * i) for i in range(12)])
    groups = np.repeat(np.arange(4), 3)
    scores = np.array([0.99, 0.98, 0.97, 0.9, 0.85, 0.7, 0.95, 0.6, 0.5, 0.4, 0.3, 0.2])
    return grasps, scores, groups


def test_spreading_takes_each_anchors_best_above_the_floor_in_the_drawn_order() -> None:
    grasps, scores, groups = spread_groups()
    assert select(grasps, scores, 3).indices.tolist() == [0, 1, 2]  # best first: one group
    chosen = select(grasps, scores, 3, groups=groups, group_order=[3, 2, 1, 0],
                    spread_min_score=0.8)  # fmt: skip
    # Group 3 is below the floor; 2, 1 and 0 give their best; the answer is best first.
    assert chosen.indices.tolist() == [0, 6, 3]
    other = select(grasps, scores, 3, groups=groups, group_order=[1, 0, 2, 3],
                   spread_min_score=0.8)  # fmt: skip
    assert other.indices.tolist() == [0, 6, 3]  # the same three types, any order drawn
    two = select(grasps, scores, 2, groups=groups, group_order=[2, 1, 0, 3],
                 spread_min_score=0.8)  # fmt: skip
    assert two.indices.tolist() == [6, 3]  # the drawn order decides which types, not rank
    # Past the groups above the floor, the rest follow (and the answer is best first).
    many = select(grasps, scores, 5, groups=groups, group_order=[0, 1, 2, 3],
                  spread_min_score=0.8)  # fmt: skip
    assert many.indices.tolist() == [0, 1, 2, 6, 3]  # all of them best first
    # Candidates drawn from the prior (-1) are never spread, only ranked.
    prior = select(grasps, scores, 2, groups=np.full(12, -1), group_order=[0, 1],
                   spread_min_score=0.8)  # fmt: skip
    assert prior.indices.tolist() == [0, 1]
    # min_score still drops first.
    floor = select(grasps, scores, 3, groups=groups, group_order=[2, 1, 0, 3],
                   spread_min_score=0.8, min_score=0.96)  # fmt: skip
    assert floor.indices.tolist() == [0, 1, 2] and floor.below_min_score == 9


def test_successive_requests_spread_over_the_pulleys_grasp_types() -> None:
    """The committed pulley decoder and evaluator: five seeded requests of 20 on one pose come
    near more of its primitives with spreading than best first, every pick above 0.8."""
    import hashlib

    from grasp.objects import load_asset
    from grasp.primitives import read_primitives
    from service.anchors import grasp_distance
    from service.bootstrap import MODELS_DIR
    from service.registry import load_evaluator

    obj = load_asset("pulley")
    planes = stable_planes(obj.metadata_json())
    prims = read_primitives(MODELS_DIR.parent / "assets/primitives/pulley.csv", obj=obj)
    rows = np.hstack([prims.grasps, prims.planes])
    poses: list[int | None] = [int(p) for p in prims.stable_poses]
    data = (MODELS_DIR / "pulley.onnx").read_bytes()
    decoder = load_decoder(data, object_id="pulley", version=1, sha256="x", planes=planes,
                           primitives=(rows, poses))  # fmt: skip
    evaluator_bytes = EVALUATOR_ONNX.read_bytes()
    evaluator = load_evaluator(evaluator_bytes, object_id="pulley", version=1,
                               sha256=hashlib.sha256(evaluator_bytes).hexdigest(), planes=planes)
    assert evaluator.scorer is not None
    table = TablePlane(plane=np.asarray(planes[0]), stable_pose=0)
    own = prims.grasps[prims.stable_poses == 0]

    def covered(config_spread: float | None) -> tuple[int, float]:
        config = replace(default_sampler_config(), spread_min_score=config_spread)
        near: set[int] = set()
        lowest = 1.0
        for seed in range(5):
            result = sample(decoder, table, 20, seed=seed, config=config,
                            scorer=evaluator.scorer)  # fmt: skip
            assert result.scores is not None and result.ranked
            assert np.all(np.diff(result.scores) <= 0)  # best first, spread or not
            lowest = min(lowest, float(result.scores.min()))
            close = grasp_distance(own, result.grasps) <= 1.0
            near |= set(np.flatnonzero(close.any(axis=1)).tolist())
        return len(near), lowest

    best_first, _ = covered(None)
    spread, lowest = covered(0.8)
    assert spread >= best_first + 8 and lowest >= 0.8, (best_first, spread)


def test_without_scores_the_order_is_kept_unranked() -> None:
    grasps, _ = clusters()
    chosen = select(grasps, None, 4, min_score=0.5)
    assert chosen.indices.tolist() == [0, 1, 2, 3] and not chosen.ranked
    assert rank(grasps, None, 50).tolist() == list(range(11))


def test_nan_scores_rank_last() -> None:
    grasps, scores = clusters()
    scores[3] = np.nan
    assert rank(grasps, scores, 3).tolist() == [0, 4, 6]


def test_mismatched_scores_are_refused() -> None:
    grasps, scores = clusters()
    with pytest.raises(ValueError, match="10 scores for 11 grasps"):
        rank(grasps, scores[:10], 3)


def test_sampler_ranks_with_an_exported_evaluator(tmp_path: Path) -> None:
    decoder = load_decoder(
        tiny_decoder_onnx("pulley", pulley_planes()),
        object_id="pulley",
        version=1,
        sha256="x",
        planes=stable_planes(pulley_model().metadata_json()),
    )
    plane = np.asarray(pulley_planes()[0])
    table = TablePlane(plane=plane, stable_pose=0)
    # An evaluator that learnt "wide spread succeeds, mostly" from labelled decoder samples
    # (15 % of the labels flipped, so its scores are graded, not all 0 or 1).
    pool = sample(decoder, table, 600, seed=1)
    labels = (pool.grasps[:, 7] > 0.6) ^ (np.random.default_rng(0).random(600) < 0.15)
    labelled = labelled_from_arrays(pool.grasps, np.tile(plane, (600, 1)), labels)
    result = fit_evaluator(labelled, replace(default_evaluator_config(), max_epochs=60))
    path = export_evaluator(result, tmp_path / "pulley.evaluator.onnx", "pulley").path
    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    check_evaluator(session, pulley_planes())  # what the registry runs before serving it
    with pytest.raises(ValueError, match="an evaluator takes inputs"):
        check_evaluator(decoder.session, pulley_planes())
    scorer = evaluator_scorer(session)
    served, note = serving_scorer(path.read_bytes(), session, new_session, pulley_planes())
    assert isinstance(served, ServedEvaluator) and note is None
    assert sample(decoder, table, 16, seed=5, scorer=served).grasps.tolist() == sample(
        decoder, table, 16, seed=5, scorer=scorer
    ).grasps.tolist()

    unranked = sample(decoder, table, 16, seed=5)
    # The distinct rule alone first (no floor): 16 distinct grasps, none a near-copy.
    plain = replace(default_sampler_config(), distinct_min_score=None)
    ranked = sample(decoder, table, 16, seed=5, config=plain, scorer=scorer)
    assert not unranked.ranked and unranked.scores is None
    assert ranked.ranked and ranked.grasps.shape == (16, 8) and ranked.scores is not None
    np.testing.assert_allclose(ranked.scores, scorer(ranked.grasps, plane), atol=1e-6)
    assert ranked.scores.mean() > scorer(unranked.grasps, plane).mean()
    assert ranked.decoded >= 16 * default_sampler_config().rank_oversample
    assert "near-copies" not in (ranked.detail or "")
    picked = ranked.grasps
    for i in range(16):  # so no two returned grasps are near-copies
        others = np.delete(np.arange(16), i)
        close = np.linalg.norm(picked[others, :3] - picked[i, :3], axis=1) < 0.01
        same = np.degrees(quat.angle_between(picked[others, 3:7], picked[i, 3:7])) < 15.0
        spread = np.degrees(np.abs(picked[others, 7] - picked[i, 7])) < 15.0
        assert not np.any(close & same & spread)

    # With the default floor (0.9) this graded evaluator's doubtful distinct grasps give
    # way to near-copies of the trusted ones: every grasp returned scores at least 0.9.
    floored = sample(decoder, table, 16, seed=5, scorer=scorer)
    assert floored.scores is not None and floored.grasps.shape == (16, 8)
    assert np.all(floored.scores >= 0.9) and "near-copies" in (floored.detail or "")

    # The same seed and batch sizes decode the very candidates the ranked call scored.
    scored = math.ceil(16 * default_sampler_config().rank_oversample)
    candidates = sample(decoder, table, scored, seed=5)
    every = scorer(candidates.grasps, plane)
    assert ranked.scores[0] == pytest.approx(every.max(), abs=1e-9)
    threshold = float(np.sort(every)[-5])
    strict = sample(decoder, table, 16, seed=5, scorer=scorer, min_score=threshold)
    assert strict.scores is not None and 1 <= strict.grasps.shape[0] <= 5
    assert np.all(strict.scores >= threshold) and not strict.complete
    below = f"{scored - 5} of {scored} scored candidates were below min_score"
    assert below in (strict.detail or "")


def greedy_reference(
    grasps: np.ndarray, scores: np.ndarray, n: int, min_score: float | None, fill: bool
) -> list[int]:
    """The selection rule of `service.ranking`, one candidate at a time, in plain Python."""
    cos_half, max_spread = math.cos(math.radians(15.0) / 2.0), math.radians(15.0)
    keyed = [(-s if math.isfinite(s) else math.inf, i) for i, s in enumerate(scores)]
    order = [i for _, i in sorted(keyed) if min_score is None or scores[i] >= min_score]

    def near(i: int, j: int) -> bool:
        a, b = grasps[i], grasps[j]
        return bool(
            math.dist(a[:3], b[:3]) < 0.01
            and abs(float(np.dot(a[3:7], b[3:7]))) > cos_half
            and abs(a[7] - b[7]) < max_spread
        )

    taken: list[int] = []
    passed_over: list[int] = []
    for i in order:
        if len(taken) == n:
            break
        if any(near(t, i) for t in taken):
            passed_over.append(i)
        else:
            taken.append(i)
    if fill:
        taken += passed_over[: n - len(taken)]
    return taken


@pytest.mark.parametrize("seed", range(6))
def test_select_is_the_greedy_rule_on_crowded_candidates(seed: int) -> None:
    rng = np.random.default_rng(seed)
    # Up to several hundred candidates in a few cm (many near-copies), some NaN scores.
    count = (40, 160, 700)[seed % 3]
    assert 700 * 700 > 2 * NEAR_BLOCK_ENTRIES  # 700 take several blocks of comparisons
    grasps = np.empty((count, 8))
    crowded = seed % 2 == 0
    grasps[:, :3] = rng.normal(0.0, 0.004 if crowded else 0.02, (count, 3))
    q = rng.normal(size=(count, 4))
    q[:, :3] *= 0.05 if crowded else 0.2  # orientations close to one another
    grasps[:, 3:7] = q / np.linalg.norm(q, axis=1, keepdims=True)
    grasps[:, 7] = rng.uniform(0.0, 0.5, count)
    scores = rng.uniform(size=count)
    scores[rng.integers(0, count, 3)] = np.nan
    # A few picks end in the first block of rows; count // 4 and count span several.
    cases = ((8, None, True), (count // 4, None, True), (count, 0.3, True), (count, None, False))
    for n, min_score, fill in cases:
        chosen = select(grasps, scores, n, min_score=min_score, fill=fill)
        assert chosen.indices.tolist() == greedy_reference(grasps, scores, n, min_score, fill)
    if crowded:  # the fill of near-copies is exercised too
        assert 0 < select(grasps, scores, count).near_copies < count


def new_session(graph: bytes) -> ort.InferenceSession:
    return ort.InferenceSession(graph, session_options(), providers=["CPUExecutionProvider"])


def random_grasps(count: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    grasps = np.empty((count, 8))
    grasps[:, :3] = rng.normal(0.0, 0.06, (count, 3))
    q = rng.normal(size=(count, 4))
    grasps[:, 3:7] = q / np.linalg.norm(q, axis=1, keepdims=True) * np.sign(q[:, 3:])
    grasps[:, 7] = rng.uniform(0.0, math.pi / 2, count)
    return grasps


def test_the_served_evaluator_gives_the_exported_scores() -> None:
    onnx_bytes = EVALUATOR_ONNX.read_bytes()
    session = new_session(onnx_bytes)
    served, note = serving_scorer(onnx_bytes, session, new_session, pulley_planes())
    assert isinstance(served, ServedEvaluator) and note is None
    exported = evaluator_scorer(session)
    decoder = load_decoder(
        EVALUATOR_ONNX.with_name("pulley.onnx").read_bytes(),
        object_id="pulley",
        version=1,
        sha256="x",
        planes=stable_planes(pulley_model().metadata_json()),
    )
    table = TablePlane(plane=np.asarray(pulley_planes()[0]), stable_pose=0)
    # Random grasps (mostly poor) and the shipped decoder's (mostly good).
    grasps = np.concatenate([random_grasps(300, 1), sample(decoder, table, 200, seed=3).grasps])
    # The stable planes, and planes it has not seen: tilted, and a normal not of unit length.
    planes = [*map(np.asarray, pulley_planes()), np.array([-0.2, 0.5, 0.8, -0.01]) / 0.9644,
              np.array([0.0, 0.0, 2.0, 0.04])]
    every = []
    for plane in planes:
        got, expected = served(grasps, plane), exported(grasps, plane)
        # float32 sums in another order: the refit pulley evaluator differs by up to 1.2e-5
        # on one score of 500; a wrong feature or weight moves scores by 1e-2 and more.
        np.testing.assert_allclose(got, expected, atol=3e-5)
        every.append(expected)
    assert np.ptp(np.concatenate(every)) > 0.5  # graded scores, not one value everywhere
    assert served(grasps[:0], planes[0]).shape == (0,)


def test_an_evaluator_the_rewrite_does_not_know_is_served_as_exported() -> None:
    model = onnx.load(str(EVALUATOR_ONNX))
    for prop in model.metadata_props:
        if prop.key == "features":
            prop.value = prop.value.replace("spread", "finger_spread")
    renamed = model.SerializeToString()
    session = new_session(renamed)
    scorer, note = serving_scorer(renamed, session, new_session, pulley_planes())
    assert not isinstance(scorer, ServedEvaluator)
    assert note is not None and "finger_spread" in note
    grasps, plane = random_grasps(20, 2), np.asarray(pulley_planes()[0])
    np.testing.assert_array_equal(scorer(grasps, plane), evaluator_scorer(session)(grasps, plane))


def test_the_served_evaluator_computes_the_finger_clearances_as_the_exported_one() -> None:
    # The shipped cinder block evaluator has the finger-clearance features.
    path = EVALUATOR_ONNX.with_name("cinder_block.evaluator.onnx")
    onnx_bytes = path.read_bytes()
    meta = {p.key: p.value for p in onnx.load_from_string(onnx_bytes).metadata_props}
    assert "finger_clearance_min_m" in meta["features"]
    session = new_session(onnx_bytes)
    plane = np.array([0.0, 0.0, 1.0, 0.04])
    served, note = serving_scorer(onnx_bytes, session, new_session, [plane])
    assert isinstance(served, ServedEvaluator) and note is None
    # Grasps around the block, many with a finger in or at a wall: the clearances matter.
    grasps = random_grasps(600, 4)
    grasps[:, :3] *= 1.5
    got, expected = served(grasps, plane), evaluator_scorer(session)(grasps, plane)
    np.testing.assert_allclose(got, expected, atol=AGREEMENT)
    assert np.ptp(expected) > 0.5

    # Without the planes in its metadata the rewrite cannot compute them: served as exported.
    model = onnx.load_from_string(onnx_bytes)
    kept = [p for p in model.metadata_props if p.key != "hull_planes"]
    del model.metadata_props[:]
    model.metadata_props.extend(kept)
    stripped = model.SerializeToString()
    scorer, note = serving_scorer(stripped, new_session(stripped), new_session, [plane])
    assert not isinstance(scorer, ServedEvaluator) and note is not None and "hull_planes" in note
    np.testing.assert_allclose(scorer(grasps, plane), expected, atol=1e-6)


def test_a_rewrite_that_scores_otherwise_is_not_served() -> None:
    # The agreement check is loose enough for float32 rounding (AGREEMENT) and still
    # catches a rewritten graph whose largest weight is 0.1 % off.
    onnx_bytes = EVALUATOR_ONNX.with_name("cinder_block.evaluator.onnx").read_bytes()
    session = new_session(onnx_bytes)
    plane = np.array([0.0, 0.0, 1.0, 0.04])

    def skewed_session(graph: bytes) -> ort.InferenceSession:
        model = onnx.load_from_string(graph)
        weights = [t for t in model.graph.initializer if t.data_type == onnx.TensorProto.FLOAT]
        largest = max(weights, key=lambda t: math.prod(t.dims))
        values = onnx.numpy_helper.to_array(largest) * np.float32(1.001)
        largest.CopyFrom(onnx.numpy_helper.from_array(values, largest.name))
        return new_session(model.SerializeToString())

    scorer, note = serving_scorer(onnx_bytes, session, skewed_session, [plane])
    assert not isinstance(scorer, ServedEvaluator)
    assert note is not None and "differ from the evaluator's" in note
    grasps = random_grasps(64, 5)
    np.testing.assert_array_equal(scorer(grasps, plane), evaluator_scorer(session)(grasps, plane))
    served, note = serving_scorer(onnx_bytes, session, new_session, [plane])
    assert isinstance(served, ServedEvaluator) and note is None
