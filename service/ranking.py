"""Ranking sampled grasps by their evaluator score while keeping them diverse (pure numpy).

The sampler over-samples the decoder, scores every candidate with the object's evaluator
(`training.evaluator`: calibrated P(success) in [0, 1]) and calls `select` to keep n:

1. candidates scored below `min_score` are dropped (the response then holds fewer than n,
   and says so);
2. the rest are taken best first, greedily: a candidate that is a near-copy of one already
   taken (position within `min_distance_m`, orientation within `min_angle_deg` and spread
   within `min_angle_deg`) is passed over, so the answer is not n copies of the single best
   grasp: a cell whose first grasp is blocked needs a different second one;
3. if fewer than n distinct grasps pass, the passed-over near-copies fill the rest, best
   first, after the distinct ones (n is what the cell asked for; the detail says how many
   are near-copies).

With `distinct_min_score` (the service's `HGG_RANK_DISTINCT_MIN_SCORE`) steps 2 and 3 look
first at the candidates scoring at least that: a distinct grasp the evaluator doubts does
not displace a near-copy of a grasp it trusts. Only when those and their near-copies are
fewer than n do the candidates below it follow, distinct ones first, then best first. On
a part whose good grasps lie in a small region (the cinder block lying on a side wall has
one grasp type) the answer otherwise went down the ranking to distinct grasps: its served
grasps that failed there had scored 0.67 on average.

Spread over grasp types: when the candidates were drawn around the primitives' latent
anchors (`service.anchors`) the sampler passes each one's anchor (`groups`) and an order to
visit the anchors in (`group_order`, drawn per request). Step 2 then first takes, anchor by
anchor in that order, the best candidate of each anchor that scores at least
`spread_min_score`, and only then the rest best first. Best first alone returns the same
few grasp types to every request (the pulley's 200 served grasps came near 0.55 of its
primitives, its candidates near 0.96); visiting the types in a random order keeps every
pick above the floor and spreads the answers of successive requests over the object. The
answer is still ordered by score, best first (the distinct picks, then any fill).

Without scores (no evaluator) `select` keeps the first n in the sampler's order: unranked.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from grasp.finger_clearance import CLEARANCE_CAP_M, POINTS_PER_FINGER, point_coefficients
from grasp.gripper import PRE_GRASP_DISTANCE_M
from grasp.vector import near_copies
from service.pipeline import APPROACH_MATRIX, OUTER_LEFT, OUTER_RIGHT, ROTATION_COEFFICIENTS

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

DEFAULT_MIN_DISTANCE_M = 0.01
"""Grasps closer than 1 cm ..."""
DEFAULT_MIN_ANGLE_DEG = 15.0
"""... and within 15 degrees (orientation and spread) are near-copies. 1 cm is under half a
finger's width (24 mm, `grasp.gripper.FINGER_WIDTH_M`): the fingers land on the same spots."""

EVALUATOR_INPUTS = ("grasp", "plane")
EVALUATOR_OUTPUT = "score"


@dataclass(frozen=True)
class Selection:
    """Which candidates to return, in the order to return them."""

    indices: IntArray
    """Rows of the candidate array: the distinct picks best first, then any fill."""
    requested: int
    candidates: int
    below_min_score: int
    """Candidates dropped for a score below `min_score`."""
    near_copies: int
    """Returned grasps that are near-copies of a better returned one (the fill)."""
    ranked: bool
    below_distinct_floor: int = 0
    """Returned grasps scoring below `distinct_min_score`: taken because the candidates
    above it and their near-copies were fewer than n."""

    def notes(self, min_score: float | None) -> list[str]:
        """Sentences for the response's `detail` (empty when nothing needs saying)."""
        out: list[str] = []
        if self.below_min_score:
            out.append(
                f"{self.below_min_score} of {self.candidates} scored candidates were below "
                f"min_score {min_score}"
            )
        if self.indices.size < self.requested and self.ranked:
            out.append(f"{self.indices.size} of {self.requested} grasps passed")
        if self.near_copies:
            copies = (
                "grasp is a near-copy of a better one"
                if self.near_copies == 1
                else "grasps are near-copies of better ones"
            )
            out.append(f"{self.near_copies} {copies} (not enough distinct candidates)")
        if self.below_distinct_floor:
            out.append(
                f"{self.below_distinct_floor} of the grasps score below the distinct floor "
                "(not enough candidates above it)"
            )
        return out


def select(
    grasps: ArrayLike,
    scores: ArrayLike | None,
    n: int,
    *,
    min_score: float | None = None,
    min_distance_m: float = DEFAULT_MIN_DISTANCE_M,
    min_angle_deg: float = DEFAULT_MIN_ANGLE_DEG,
    fill: bool = True,
    groups: ArrayLike | None = None,
    group_order: ArrayLike | None = None,
    spread_min_score: float | None = None,
    distinct_min_score: float | None = None,
) -> Selection:
    """Choose up to `n` of the `(N, 8)` canonical `grasps` by `scores` (see the module doc).

    `fill=False` returns only distinct grasps, possibly fewer than n (`distinct_min_score`
    is then not used). `groups` `(N,)` (an anchor per candidate, -1 for none), `group_order`
    (the anchors in the order to visit) and `spread_min_score` together spread the picks
    over the anchors.
    """
    arr = np.asarray(grasps, dtype=np.float64).reshape(-1, 8)
    total = arr.shape[0]
    if n < 0:
        raise ValueError(f"n must be >= 0, got {n}")
    if scores is None:
        return Selection(np.arange(min(n, total), dtype=np.int64), n, total, 0, 0, False)
    s = np.asarray(scores, dtype=np.float64).reshape(-1)
    if s.shape[0] != total:
        raise ValueError(f"{s.shape[0]} scores for {total} grasps")
    s = np.where(np.isfinite(s), s, -np.inf)  # a NaN score ranks last, never first
    order = np.argsort(-s, kind="stable")
    below = 0
    if min_score is not None:
        passing = s[order] >= min_score
        below = int((~passing).sum())
        order = order[passing]

    spread = False
    if groups is not None and group_order is not None and spread_min_score is not None:
        order = _spread_order(order, s, np.asarray(groups), np.asarray(group_order),
                              spread_min_score)  # fmt: skip
        spread = True
    low = np.empty(0, np.int64)
    if distinct_min_score is not None and fill:
        trusted = s[order] >= distinct_min_score
        if trusted.any():
            order, low = order[trusted], order[~trusted]
    picks, passed_over = _greedy_distinct(
        arr[order], n, min_distance_m=min_distance_m, min_angle_deg=min_angle_deg
    )
    near_copies = 0
    if fill and picks.size < n:
        extra = passed_over
        if spread:  # `order` put each anchor's best first, out of rank: the best copies fill
            extra = extra[np.argsort(-s[order[extra]], kind="stable")]
        extra = extra[: n - picks.size]
        picks = np.concatenate([picks, extra])
        near_copies = int(extra.size)
    indices = order[picks] if picks.size else np.empty(0, np.int64)
    if spread and indices.size:  # best first; the fill stays after the distinct picks
        distinct = indices[: indices.size - near_copies]
        distinct = distinct[np.argsort(-s[distinct], kind="stable")]
        indices = np.concatenate([distinct, indices[distinct.size :]])
    below_floor = 0
    if low.size and indices.size < n:  # below the floor: distinct ones first, then best first
        ranked_low = low[np.argsort(-s[low], kind="stable")]
        taken, rest = _greedy_distinct(
            arr[ranked_low], n - indices.size, min_distance_m=min_distance_m,
            min_angle_deg=min_angle_deg,
        )  # fmt: skip
        more = np.concatenate([taken, rest])[: n - indices.size]
        indices = np.concatenate([indices, ranked_low[more]])
        below_floor = int(more.size)
    return Selection(
        indices.astype(np.int64), n, total, below, near_copies, True, below_floor
    )


def _spread_order(
    order: IntArray, scores: FloatArray, groups: IntArray, group_order: IntArray, floor: float
) -> IntArray:
    """`order` (candidates best first) with each group's best candidate scoring at least
    `floor` moved to the front, groups in `group_order`."""
    g = groups.reshape(-1)[order]
    eligible = (g >= 0) & (scores[order] >= floor)
    # The first eligible position of each group in `order` is its best candidate.
    ids, first = np.unique(g[eligible], return_index=True)
    best = np.flatnonzero(eligible)[first]
    visits = group_order.reshape(-1)
    # Each group's place in the visit (groups the order does not name go last).
    place = np.full(max(int(ids.max(initial=-1)), int(visits.max(initial=-1))) + 1, visits.size)
    place[visits] = np.arange(visits.size)
    front = best[np.argsort(place[ids], kind="stable")]
    rest = np.ones(order.size, dtype=bool)
    rest[front] = False
    return np.concatenate([order[front], order[rest]]).astype(np.int64)


NEAR_BLOCK_ENTRIES = 1 << 16
"""Candidate pairs `_greedy_distinct` compares in one block at most (about 1 MB of float64)."""
MIN_BLOCK_ROWS = 64
"""Rows of a block, at least; else twice the picks still wanted. A request for 32 out of 256
candidates takes its picks from the first 40 or so rows: comparing all 256 rows with each
other cost 0.3 ms more than the rows it needs (pulley, n = 32)."""


def _greedy_distinct(
    ranked: FloatArray, n: int, *, min_distance_m: float, min_angle_deg: float
) -> tuple[IntArray, IntArray]:
    """Greedy selection over `(M, 8)` grasps in rank order: `(taken, passed_over)` row
    indices, each ascending. A row is taken unless it is a near-copy (`select`) of a row
    taken before it, until n are taken; `passed_over` are the rows skipped as near-copies
    so far (when fewer than n were taken: every row not taken).

    The near-copy relation is computed a block of rows at a time (about twice the picks
    still wanted) against the rows ranked after them, in a few numpy calls per block, and
    packed into one Python int per row: finding the next unmarked row is then a few int
    operations, and a pick one `|=` (a numpy call per row or per pick costs more than the
    whole block)."""
    total = ranked.shape[0]
    marked = 0  # bit i: row i is a near-copy of a taken row (a taken row marks itself too)
    taken: list[int] = []
    start = 0
    while start < total and len(taken) < n:
        wanted = max(MIN_BLOCK_ROWS, 2 * (n - len(taken)))
        stop = min(total, start + max(1, min(wanted, NEAR_BLOCK_ENTRIES // (total - start))))
        near = near_copies(
            ranked[start:stop],
            ranked[start:],
            min_distance_m=min_distance_m,
            min_angle_deg=min_angle_deg,
        )
        packed = np.packbits(near, axis=1, bitorder="little")
        width, rows = packed.shape[1], packed.tobytes()
        row = start
        while len(taken) < n:
            unmarked = ~marked >> row  # its lowest set bit is the next row not marked
            row += (unmarked & -unmarked).bit_length() - 1
            if row >= stop:
                break
            taken.append(row)
            j = row - start
            marked |= int.from_bytes(rows[j * width : (j + 1) * width], "little") << start
            row += 1
        start = stop
    chosen = np.asarray(taken, dtype=np.int64)
    bits = np.frombuffer(marked.to_bytes(total // 8 + 1, "little"), dtype=np.uint8)
    passed = np.unpackbits(bits, bitorder="little")[:total].astype(bool)
    # A row reached unmarked is taken, so when fewer than n were taken every other row was
    # marked: passed over.
    passed[chosen] = False
    return chosen, np.flatnonzero(passed).astype(np.int64)

def rank(
    grasps: ArrayLike,
    scores: ArrayLike | None,
    n: int,
    min_score: float | None = None,
    min_distance_m: float = DEFAULT_MIN_DISTANCE_M,
    min_angle_deg: float = DEFAULT_MIN_ANGLE_DEG,
) -> IntArray:
    """The indices `select` returns (best distinct grasps first, near-copies to fill)."""
    return select(
        grasps,
        scores,
        n,
        min_score=min_score,
        min_distance_m=min_distance_m,
        min_angle_deg=min_angle_deg,
    ).indices


def evaluator_scorer(session: Any) -> Callable[[FloatArray, FloatArray], FloatArray]:
    """A sampler `Scorer` from an onnxruntime session of an evaluator graph
    (`grasp [N, 8]`, `plane [N, 4]` -> `score [N]`): `(grasps, plane (4,)) -> scores`."""

    def score(grasps: FloatArray, plane: FloatArray) -> FloatArray:
        count = grasps.shape[0]
        if count == 0:
            return np.empty(0)
        table = np.broadcast_to(np.asarray(plane, dtype=np.float32), (count, 4)).copy()
        (out,) = session.run(
            [EVALUATOR_OUTPUT],
            {"grasp": np.ascontiguousarray(grasps, dtype=np.float32), "plane": table},
        )
        return np.asarray(out, dtype=np.float64).reshape(count)

    return score


WARMUP_GRASP = (0.0, 0.0, 0.1, 1.0, 0.0, 0.0, 0.0, 0.0)
"""A grasp for the warm-up inference: 10 cm up the object frame's z, approaching down."""


def check_evaluator(session: Any, planes: Sequence[ArrayLike]) -> None:
    """`ValueError` unless `session` is an evaluator graph (`grasp [N, 8]`, `plane [N, 4]`
    -> `score [N]`) giving finite scores in [0, 1]; its one inference per table plane is
    also the warm-up, for the registry to call before it serves the evaluator."""
    inputs = sorted(i.name for i in session.get_inputs())
    outputs = [o.name for o in session.get_outputs()]
    if inputs != sorted(EVALUATOR_INPUTS) or EVALUATOR_OUTPUT not in outputs:
        raise ValueError(
            f"an evaluator takes inputs {EVALUATOR_INPUTS} and gives {EVALUATOR_OUTPUT!r}; "
            f"this graph takes {inputs} and gives {outputs}"
        )
    tables = planes or [np.array([0.0, 0.0, 1.0, 0.0])]
    grasps = np.tile(np.asarray(WARMUP_GRASP), (len(tables), 1))
    scores = evaluator_scorer(session)
    for i, plane in enumerate(tables):
        got = scores(grasps[i : i + 1], np.asarray(plane, dtype=np.float64))
        if got.shape != (1,) or not np.all(np.isfinite(got)) or not 0.0 <= got[0] <= 1.0:
            raise ValueError(f"the warm-up inference gave {got!r}; scores must be in [0, 1]")


# ------------------------------------------------------------- the served evaluator graph

FEATURE_NAMES = (
    "rel_x", "rel_y", "rel_z",
    "x_axis_x", "x_axis_y", "x_axis_z",
    "approach_x", "approach_y", "approach_z",
    "spread",
    "normal_a", "normal_b", "normal_c", "offset_d",
    "height_m", "pre_grasp_height_m", "approach_dot_normal", "x_axis_dot_normal",
    "distance_m", "distance_along_table_m", "approach_towards_centre",
)  # fmt: skip
"""The features `training.evaluator.grasp_features` computes, in its order: what
`compile_evaluator` rewrites (an evaluator whose metadata lists other features is served as
it is)."""
GEOMETRY_FEATURE_NAMES = (
    "finger1_clearance_m", "finger2_clearance_m", "finger3_clearance_m",
    "finger_clearance_min_m",
)  # fmt: skip
"""`training.evaluator.GEOMETRY_FEATURE_NAMES`: when an evaluator's features end with these,
the rewritten graph computes them as `grasp.finger_clearance` does, from the hulls' planes
and the finger points the evaluator holds."""
SPREAD_SCALE_RAD = math.pi / 2
DISTANCE_EPS_M = 1e-6
QUATERNION_EPS = 1e-9
AGREEMENT = 5e-5
"""Largest score difference accepted between the rewritten graph and the evaluator's own,
on probe grasps of every table plane (`serving_scorer`). Both are float32 and sum the same
terms in another order, so mid-range scores of a steep evaluator differ by rounding: the
shipped evaluators' worst probe differences are 1e-6 (pulley), 4.4e-6 (bent pipe) and
1.5e-5 (cinder block, session 11; its session-10 evaluator 8.4e-6), all on the tilted
table, where the planes' terms are largest. A wrong rewrite differs by orders more."""
ACTIVATION_OPS = {"relu": "Relu", "tanh": "Tanh"}
INPUTS_AFTER = 23
"""Columns of the rewritten graph's first product: `q (x) q` (16), position (3), spread,
distance to the centre, distance along the table, `approach . (position - centre)` over the
distance."""


@dataclass(frozen=True)
class _EvaluatorWeights:
    centre: FloatArray
    mean: FloatArray
    std: FloatArray
    first: tuple[FloatArray, FloatArray]
    """Every member's first layer stacked: `(M h, 21)` weights and `(M h,)` biases."""
    hidden: list[list[tuple[FloatArray, FloatArray]]]
    """Per member, its later hidden layers."""
    out: list[tuple[FloatArray, FloatArray]]
    """Per member, `(1, h)` and `(1,)`."""
    slope: float
    intercept: float
    activation: str
    hull_planes: FloatArray | None = None
    """`(H, F, 4)` when the evaluator has the finger-clearance features."""
    finger_points: FloatArray | None = None
    """`(3, P, 3)`: `grasp.finger_clearance.point_coefficients()` in float32, as the
    evaluator holds them (the planes come from its metadata, `hull_planes`)."""

    @property
    def base_features(self) -> int:
        return len(FEATURE_NAMES)


def _hull_planes(meta: dict[str, str]) -> FloatArray:
    import json

    try:
        return np.asarray(json.loads(meta["hull_planes"]), dtype=np.float64)
    except (KeyError, ValueError, TypeError) as exc:
        raise ValueError(f"no usable hull_planes in the metadata ({exc})") from None


def _evaluator_weights(model: Any) -> _EvaluatorWeights:
    """The constants of a `training.evaluator` export, by their torch names; ValueError when
    the graph is not one (other features, activation or layout)."""
    import json

    from onnx import numpy_helper

    meta = {p.key: p.value for p in model.metadata_props}
    try:
        features = tuple(json.loads(meta["features"]))
        args = json.loads(meta["model_args"])
    except (KeyError, ValueError) as exc:
        raise ValueError(f"no features or model_args in the metadata ({exc})") from None
    geometry = features == FEATURE_NAMES + GEOMETRY_FEATURE_NAMES
    if features != FEATURE_NAMES and not geometry:
        raise ValueError(f"features {features} are not the ones this service rewrites")
    activation = str(args.get("activation"))
    if activation not in ACTIVATION_OPS:
        raise ValueError(f"activation {activation!r}")
    tensors = {t.name: numpy_helper.to_array(t).astype(np.float64) for t in model.graph.initializer}
    for node in model.graph.node:  # torch exports some constants as Constant nodes
        if node.op_type == "Constant" and node.attribute and node.attribute[0].HasField("t"):
            tensors.setdefault(node.output[0], numpy_helper.to_array(node.attribute[0].t))
    members, layers = int(args["members"]), int(args["hidden_layers"])
    try:
        first_w, first_b, hidden, out = [], [], [], []
        for m in range(members):
            prefix = f"net.members.{m}."
            first_w.append(tensors[f"{prefix}0.weight"])
            first_b.append(tensors[f"{prefix}0.bias"])
            hidden.append(
                [(tensors[f"{prefix}{2 * k}.weight"], tensors[f"{prefix}{2 * k}.bias"])
                 for k in range(1, layers)]
            )
            out.append((tensors[f"{prefix}{2 * layers}.weight"],
                        tensors[f"{prefix}{2 * layers}.bias"]))
        weights = _EvaluatorWeights(
            centre=tensors["net.centre"].reshape(3),
            mean=tensors["net.feature_mean"].reshape(-1),
            std=tensors["net.feature_std"].reshape(-1),
            first=(np.concatenate(first_w), np.concatenate(first_b)),
            hidden=hidden,
            out=out,
            slope=float(tensors["slope"]),
            intercept=float(tensors["intercept"]),
            activation=activation,
            hull_planes=_hull_planes(meta) if geometry else None,
            finger_points=(
                np.stack(point_coefficients()).astype(np.float32).astype(np.float64)
                if geometry
                else None
            ),
        )
    except KeyError as exc:
        raise ValueError(f"no constant {exc} in the graph") from None
    width = len(features)
    if weights.first[0].shape[1] != width or weights.std.shape != (width,):
        raise ValueError(f"first layers of shape {weights.first[0].shape}")
    if weights.finger_points is not None and (
        weights.finger_points.shape != (3, 3 * POINTS_PER_FINGER, 3)
        or weights.hull_planes is None
        or weights.hull_planes.ndim != 3
        or weights.hull_planes.shape[2] != 4
    ):
        raise ValueError("finger-clearance constants of unexpected shapes")
    return weights


def compile_evaluator(onnx_bytes: bytes) -> tuple[bytes, _EvaluatorWeights]:
    """The served form of a `training.evaluator` export: the same scores in about a third
    of the graph nodes (onnxruntime spends microseconds on every node, whatever its size).

    The features that are linear in `q (x) q`, the position and the spread (all but three)
    and their standardisation fold into the first layers of the members, stacked into one
    product whose matrix depends on the table (`ServedEvaluator.terms`); the members' outputs,
    their mean and the Platt calibration fold into the last product. Returns the graph
    (inputs `grasp (N, 8)` float64, `weights (23, M h)`, `bias (1, M h)`, `along (3, 3)`
    float64; output `score (N,)` float32) and the evaluator's constants, for
    `ServedEvaluator`. ValueError when the graph is not an export of `training.evaluator`
    as this service knows it."""
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    w = _evaluator_weights(onnx.load_from_string(onnx_bytes))
    op = ACTIVATION_OPS[w.activation]
    constants: list[Any] = []
    nodes: list[Any] = []

    def const(name: str, value: Any, dtype: Any = np.float64) -> str:
        constants.append(numpy_helper.from_array(np.asarray(value, dtype=dtype), f"c/{name}"))
        return f"c/{name}"

    def node(kind: str, inputs: list[str], output: str | list[str], **attributes: Any) -> str:
        names = [output] if isinstance(output, str) else output
        nodes.append(helper.make_node(kind, inputs, names, name=names[0], **attributes))
        return names[0]

    position, q_raw, spread = "position", "q_raw", "spread"
    node("Split", ["grasp", const("split", [3, 4, 1], np.int64)], [position, q_raw, spread],
         axis=1)
    length = node("Max", [node("ReduceL2", [q_raw], "q_len", axes=[1], keepdims=1),
                          const("q_eps", QUATERNION_EPS)], "q_len_floor")
    q = node("Div", [q_raw, length], "q")
    outer = node("Mul", [node("MatMul", [q, const("outer_k", OUTER_LEFT)], "q_k"),
                         node("MatMul", [q, const("outer_l", OUTER_RIGHT)], "q_l")], "q_outer")
    rel = node("Sub", [position, const("centre", w.centre.reshape(1, 3))], "rel")
    distance = node("ReduceL2", [rel], "distance", axes=[1], keepdims=1)
    along = node("ReduceL2", [node("MatMul", [rel, "along"], "rel_along")], "along_len",
                 axes=[1], keepdims=1)
    approach = node("MatMul", [outer, const("approach", APPROACH_MATRIX)], "approach")
    towards = node("Div", [
        node("ReduceSum", [node("Mul", [approach, rel], "approach_rel"), const("axis1", [1],
                                                                               np.int64)],
             "approach_dot_rel", keepdims=1),
        node("Max", [distance, const("distance_eps", DISTANCE_EPS_M)], "distance_floor"),
    ], "towards_neg")
    inputs = node("Concat", [outer, position, spread, distance, along, towards], "inputs",
                  axis=1)
    first_pre = node("Gemm", [inputs, "weights", "bias"], "first_pre")
    if w.hull_planes is not None and w.finger_points is not None:
        first_pre = node("Add", [first_pre, _clearance_nodes(w, outer, position, spread,
                                                             const, node)], "first_pre_geo")
    hidden = node(op, [first_pre], "first")
    hidden32 = node("Cast", [hidden], "first32", to=TensorProto.FLOAT)
    width = w.first[0].shape[0] // len(w.out)
    parts = [f"first32/{m}" for m in range(len(w.out))]
    node("Split", [hidden32, const("split/members", [width] * len(w.out), np.int64)], parts,
         axis=1)
    finals: list[str] = []
    for m, part in enumerate(parts):
        x = part
        for k, (weight, bias) in enumerate(w.hidden[m]):
            x = node(op, [node("Gemm", [x, const(f"w/{m}/{k}", weight, np.float32),
                                        const(f"b/{m}/{k}", bias, np.float32)],
                               f"pre/{m}/{k}", transB=1)], f"h/{m}/{k}")
        finals.append(x)
    last = node("Concat", finals, "last", axis=1) if len(finals) > 1 else finals[0]
    scale = w.slope / len(w.out)
    out_weight = np.concatenate([weight.reshape(-1) for weight, _ in w.out]) * scale
    out_bias = scale * sum(float(bias.reshape(-1)[0]) for _, bias in w.out) + w.intercept
    logit = node("Gemm", [last, const("out_w", out_weight.reshape(1, -1), np.float32),
                          const("out_b", [out_bias], np.float32)], "logit", transB=1)
    node("Reshape", [node("Sigmoid", [logit], "sigmoid"), const("flat", [-1], np.int64)],
         "score")
    graph = helper.make_graph(
        nodes,
        "hgg_served_evaluator",
        [
            helper.make_tensor_value_info("grasp", TensorProto.DOUBLE, ["N", 8]),
            helper.make_tensor_value_info("weights", TensorProto.DOUBLE,
                                          [INPUTS_AFTER, w.first[0].shape[0]]),
            helper.make_tensor_value_info("bias", TensorProto.DOUBLE, [1, w.first[0].shape[0]]),
            helper.make_tensor_value_info("along", TensorProto.DOUBLE, [3, 3]),
        ],
        [helper.make_tensor_value_info("score", TensorProto.FLOAT, ["N"])],
        initializer=constants,
    )
    served = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)],
                               producer_name="hgg-grasp-service ranking")
    onnx.checker.check_model(served)

    return bytes(served.SerializeToString()), w


def _clearance_nodes(
    w: _EvaluatorWeights,
    outer: str,
    position: str,
    spread: str,
    const: Callable[..., str],
    node: Callable[..., str],
) -> str:
    """Nodes computing the finger clearances (`grasp.finger_clearance.finger_clearance_m`
    and their minimum) and their standardised product with the first layers: `(N, M h)`.
    In float32, as the evaluator computes them (and onnxruntime's float32 kernels are the
    fast ones): points x planes is the largest tensor of the graph."""
    from onnx import TensorProto

    assert w.hull_planes is not None and w.finger_points is not None
    f32 = np.float32
    points = w.finger_points.shape[1]
    h, f = w.hull_planes.shape[0], w.hull_planes.shape[1]
    outer32 = node("Cast", [outer], "geo/outer32", to=TensorProto.FLOAT)
    position32 = node("Cast", [position], "geo/position32", to=TensorProto.FLOAT)
    spread32 = node("Cast", [spread], "geo/spread32", to=TensorProto.FLOAT)
    # The points in F_grip, homogeneous: [1, cos t, sin t] @ ([A 1], [B 0], [C 0]) stacked.
    one = node("Add", [node("Mul", [spread32, const("geo/zero", 0.0, f32)], "geo/spread0"),
                       const("geo/one", 1.0, f32)], "geo/one")
    trig = node("Concat", [one, node("Cos", [spread32], "geo/cos"),
                           node("Sin", [spread32], "geo/sin")], "geo/trig", axis=1)
    abc = np.concatenate([w.finger_points, np.zeros((3, points, 1))], axis=2)
    abc[0, :, 3] = 1.0
    local = node("Reshape", [node("MatMul", [trig, const(
        "geo/abc", abc.reshape(3, points * 4), f32)], "geo/local_flat"),
        const("geo/local_shape", [-1, points, 4], np.int64)], "geo/local")
    # To F_obj: [local 1] @ [R^T; position], R^T from q (x) q.
    rt = node("Reshape", [node("MatMul", [outer32, const(
        "geo/rot_t", ROTATION_COEFFICIENTS.transpose(2, 1, 0).reshape(16, 9), f32)],
        "geo/rt_flat"), const("geo/rt_shape", [-1, 3, 3], np.int64)], "geo/rt")
    pose = node("Concat", [rt, node("Unsqueeze", [position32, const("geo/axis1", [1],
                                                                    np.int64)],
                                    "geo/position3")], "geo/pose", axis=1)
    world = node("MatMul", [local, pose], "geo/world")
    # Signed distances to every plane: one product with the offsets as its bias.
    planes = w.hull_planes.reshape(h * f, 4)
    signed = node("Gemm", [
        node("Reshape", [world, const("geo/rows", [-1, 3], np.int64)], "geo/world_rows"),
        const("geo/plane_n", planes[:, :3].T, f32), const("geo/plane_d", planes[:, 3], f32),
    ], "geo/signed")
    per_hull = node("ReduceMax", [node("Reshape", [signed, const(
        "geo/signed_shape", [-1, points, h, f], np.int64)], "geo/signed4")], "geo/per_hull",
        axes=[3], keepdims=0)
    per_point = node("ReduceMin", [per_hull], "geo/per_point", axes=[2], keepdims=0)
    per_finger = node("Min", [node("ReduceMin", [node("Reshape", [per_point, const(
        "geo/finger_shape", [-1, 3, POINTS_PER_FINGER], np.int64)], "geo/per_finger3")],
        "geo/per_finger_raw", axes=[2], keepdims=0), const("geo/cap", CLEARANCE_CAP_M, f32)],
        "geo/per_finger")
    lowest = node("ReduceMin", [per_finger], "geo/lowest", axes=[1], keepdims=1)
    geometry = node("Cast", [node("Concat", [per_finger, lowest], "geo/features32", axis=1)],
                    "geo/features", to=TensorProto.DOUBLE)
    k = w.base_features
    weight = w.first[0][:, k:] / w.std[k:]
    return node("MatMul", [geometry, const("geo/weights", weight.T)], "geo/pre")


class ServedEvaluator:
    """A `Scorer` running `compile_evaluator`'s graph: the per-table matrices of its first
    product are computed once per plane and kept (a stable pose's, or a cell's own)."""

    def __init__(self, session: Any, weights: _EvaluatorWeights) -> None:
        self._session = session
        self._w = weights
        self._approach = APPROACH_MATRIX
        self._x_axis = ROTATION_COEFFICIENTS[:, 0, :].T.copy()
        linear = np.zeros((INPUTS_AFTER, len(FEATURE_NAMES)))
        linear[16:19, 0:3] = np.eye(3)  # rel = position - centre
        linear[:16, 3:6] = self._x_axis
        linear[:16, 6:9] = APPROACH_MATRIX
        linear[19, 9] = 1.0 / SPREAD_SCALE_RAD
        linear[20, 18] = linear[21, 19] = 1.0  # distance, distance along the table
        linear[22, 20] = -1.0  # towards the centre: -(approach . rel) / distance
        self._linear = linear
        self._terms: dict[bytes, dict[str, FloatArray]] = {}

    def terms(self, plane: FloatArray) -> dict[str, FloatArray]:
        """The graph's table inputs for `[a, b, c, d]`."""
        table = np.asarray(plane, dtype=np.float64).reshape(4)
        key = table.tobytes()
        found = self._terms.get(key)
        if found is not None:
            return found
        scale = max(float(np.linalg.norm(table[:3])), QUATERNION_EPS)
        normal, offset = table[:3] / scale, table[3] / scale
        w = self._w
        linear, constant = self._linear.copy(), np.zeros(len(FEATURE_NAMES))
        constant[0:3] = -w.centre
        constant[10:13], constant[13] = normal, offset
        linear[16:19, 14] = normal  # height: position . normal + offset
        constant[14] = offset
        linear[16:19, 15] = normal  # the pre-grasp's: height - PRE approach . normal
        linear[:16, 15] = -PRE_GRASP_DISTANCE_M * (self._approach @ normal)
        constant[15] = offset
        linear[:16, 16] = self._approach @ normal
        linear[:16, 17] = self._x_axis @ normal
        weight, bias = w.first
        k = w.base_features
        # The finger clearances' own standardisation offset (their product is in the graph).
        bias = bias - (w.mean[k:] / w.std[k:]) @ weight[:, k:].T
        weight, mean, std = weight[:, :k], w.mean[:k], w.std[:k]
        found = {
            "weights": np.ascontiguousarray((linear / std) @ weight.T),
            "bias": (((constant - mean) / std) @ weight.T + bias).reshape(1, -1),
            "along": np.eye(3) - np.outer(normal, normal),
        }
        if len(self._terms) >= MAX_CACHED_TABLES:
            self._terms.clear()  # rare: that many distinct planes are not a working set
        self._terms[key] = found
        return found

    def __call__(self, grasps: FloatArray, plane: FloatArray) -> FloatArray:
        if grasps.shape[0] == 0:
            return np.empty(0)
        feeds = {"grasp": np.ascontiguousarray(grasps, dtype=np.float64), **self.terms(plane)}
        (out,) = self._session.run([EVALUATOR_OUTPUT], feeds)
        return np.asarray(out, dtype=np.float64)


MAX_CACHED_TABLES = 256


def serving_scorer(
    onnx_bytes: bytes,
    session: Any,
    make_session: Callable[[bytes], Any],
    planes: Sequence[ArrayLike],
) -> tuple[Callable[[FloatArray, FloatArray], FloatArray], str | None]:
    """The scorer to serve an evaluator with: `ServedEvaluator` on `compile_evaluator`'s
    graph when it agrees with the evaluator's own `session` within AGREEMENT on probe
    grasps of every plane (and of a tilted table), else `evaluator_scorer(session)`; and
    why not, when not."""
    own = evaluator_scorer(session)
    try:
        graph, weights = compile_evaluator(onnx_bytes)
        served = ServedEvaluator(make_session(graph), weights)
        rng = np.random.default_rng(0)
        probe = np.empty((PROBE_GRASPS, 8))
        probe[:, :3] = rng.normal(0.0, 0.08, (PROBE_GRASPS, 3))
        q = rng.normal(size=(PROBE_GRASPS, 4))
        q *= np.where(q[:, 3:] < 0.0, -1.0, 1.0) / np.linalg.norm(q, axis=1, keepdims=True)
        probe[:, 3:7] = q
        probe[:, 7] = rng.uniform(0.0, math.pi / 2, PROBE_GRASPS)
        tilted = np.array([0.3, -0.2, 0.9, 0.02]) / np.linalg.norm([0.3, -0.2, 0.9])
        for plane in [*planes, tilted]:
            table = np.asarray(plane, dtype=np.float64)
            worst = float(np.max(np.abs(served(probe, table) - own(probe, table))))
            if not worst <= AGREEMENT:
                raise ValueError(f"its scores differ from the evaluator's by {worst:.2g}")
            served.terms(table)  # warm, and kept for the first request on this plane
    except Exception as exc:  # ValueError, onnx's checker, onnxruntime
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        return own, f"served as exported (no rewrite: {first})"
    return served, None


PROBE_GRASPS = 256
