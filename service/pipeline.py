"""The sampling pipeline as ONE onnxruntime graph: decode, make canonical, test the table.

The sampler's per-request work on a few dozen rows used to be a decoder call and a dozen
numpy calls (canonical quaternions, the hand-point clearance test of `grasp.clearance`,
approach axes, pre-grasp positions), each costing a few microseconds of call overhead for
nanoseconds of arithmetic. At model load the registry composes the object's decoder with
the same post-processing written as ONNX nodes (`compose`), so one `session.run` answers:

    inputs   z      float32 (N, n)   latents
             table  float64 (4,)     [a, b, c, d], unit normal, F_obj (one plane a request)
    outputs  grasps float64 (N, 14)  x y z qx qy qz qw theta | pre-grasp x y z | approach
             clear  bool    (N,)     usable (finite, non-zero quaternion) and clear of the
                                     table at the grasp and the pre-grasp pose

and numpy only selects rows. The decoder's plane input is the table broadcast to N rows
inside the graph. Everything after the decoder runs in float64, as the numpy path did, and
in as few nodes as the arithmetic allows (onnxruntime spends about half a microsecond on
each node, whatever its size):

- canonical grasps (`canonical_grasps` below): quaternion normalised, sign flipped to
  `qw >= 0`, spread clipped to [0, pi/2]; a row with a non-finite entry or a quaternion of
  no length is not `clear`;
- the rotation's columns as matrix products: each entry of the rotation of a unit
  quaternion is a quadratic form of it, so `q (x) q` (N, 16) times a (16, 6) matrix gives
  the approach axis (+z of F_grip, `grasp.clearance.approach_axes`) and `m`, the table
  normal in F_grip (`R^T n`; that half of the matrix is linear in the normal and is built
  per request inside the graph);
- the clearance test (`grasp.clearance.table_clearance_m`: same points, same closed form of
  the palm rims): a point `p` of F_grip is `m . p + n . position + d` above the table, and
  the points' coordinates are linear in `cos theta` and `sin theta`, so the heights of all
  of them, at the grasp and at the pre-grasp pose, are ONE product of the features
  `[m0 cos theta, m1 sin theta, m0, m1, m2, hypot(m0, m1)]` with a constant (6, 16) matrix
  (`HEIGHT_COEFFICIENTS`) plus the centre's height, then a row minimum.

`tests/service/test_pipeline.py` holds the graph to the numpy functions it replaces.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from grasp.clearance import OPEN_FINGER_LENGTH_M
from grasp.gripper import (
    GRIP_FRAME_OFFSET_M,
    KNUCKLE_LENGTH_M,
    PALM_DEPTH_M,
    PALM_RADIUS_M,
    PRE_GRASP_DISTANCE_M,
    SPREAD_AXIS_OFFSET_M,
    SPREAD_RANGE_RAD,
)

FloatArray = NDArray[np.float64]

DECODER_INPUTS = ("z", "plane")
DECODER_OUTPUT = "grasp"
INPUTS = ("z", "plane", "to_m", "heights", "offset")
OUTPUTS = ("grasps", "clear")
COLUMNS = 14
"""Columns of `grasps`: the 8 of the grasp, then pre-grasp position (3), approach (3)."""
PRE_GRASP_COLUMNS = slice(8, 11)
APPROACH_COLUMNS = slice(11, 14)

MIN_QUATERNION_NORM = 1e-6
"""A decoded quaternion shorter than this has no direction (float32 noise): the row is
unusable."""

MIN_OPSET = 13
"""The graph's nodes are written for opset 13 and later (Split takes its sizes as an input
since 13; the Reduce ops' axes move from attribute to input at 18, handled below)."""

PREFIX = "decoder/"
"""The decoder's own names are prefixed so that they cannot collide with the pipeline's."""


def _rotation_coefficients() -> NDArray[np.float64]:
    """`C[i, j, 4 k + l]`: the coefficient of `q_k q_l` in entry (i, j) of the rotation of
    the unit quaternion `q = [x, y, z, w]` (with `1 = x^2 + y^2 + z^2 + w^2`, every entry is
    a quadratic form; the same matrix as `grasp.quaternion.to_matrix`)."""
    x, y, z, w = range(4)
    terms: dict[tuple[int, int], list[tuple[float, int, int]]] = {
        (0, 0): [(1, x, x), (-1, y, y), (-1, z, z), (1, w, w)],
        (0, 1): [(2, x, y), (-2, z, w)],
        (0, 2): [(2, x, z), (2, y, w)],
        (1, 0): [(2, x, y), (2, z, w)],
        (1, 1): [(-1, x, x), (1, y, y), (-1, z, z), (1, w, w)],
        (1, 2): [(2, y, z), (-2, x, w)],
        (2, 0): [(2, x, z), (-2, y, w)],
        (2, 1): [(2, y, z), (2, x, w)],
        (2, 2): [(-1, x, x), (-1, y, y), (1, z, z), (1, w, w)],
    }
    out = np.zeros((3, 3, 16))
    for (i, j), products in terms.items():
        for coefficient, first, second in products:
            out[i, j, 4 * first + second] += coefficient
    return out


ROTATION_COEFFICIENTS = _rotation_coefficients()

APPROACH_MATRIX = ROTATION_COEFFICIENTS[:, 2, :].T.copy()
"""(16, 3): `(q (x) q) @ APPROACH_MATRIX` is the rotation's third column (+z of F_grip)."""

NORMAL_MATRIX = ROTATION_COEFFICIENTS.transpose(0, 2, 1).reshape(3, 48).copy()
"""(3, 48): `n @ NORMAL_MATRIX`, reshaped (16, 3), maps `q (x) q` to `m = R^T n`."""


def _height_coefficients() -> NDArray[np.float64]:
    """(6, 16): the heights (less the centre's) of the test points of `grasp.clearance`
    from the features `[m0 cos t, m1 sin t, m0, m1, m2, hypot(m0, m1)]`.

    Finger bases 1 and 2 are at `(K cos t, +/-(A_w + K sin t), -G)`, base 3 at `(-K, 0, -G)`,
    the open fingertips OPEN_FINGER_LENGTH_M further along +z; the palm rims' lowest points
    are `r hypot(m0, m1)` below their centres at z = -G and z = -(G + D). Columns: bases 1,
    2, 3, tips 1, 2, 3, palm front rim, palm back rim at the grasp pose, then the same eight
    at the pre-grasp pose, PRE_GRASP_DISTANCE_M further back along +z of F_grip.
    """
    g, k, a = GRIP_FRAME_OFFSET_M, KNUCKLE_LENGTH_M, SPREAD_AXIS_OFFSET_M
    tip = OPEN_FINGER_LENGTH_M - g
    at_grasp = np.array(
        [
            # base 1, base 2, base 3, tip 1, tip 2, tip 3, palm front, palm back
            [k, k, 0.0, k, k, 0.0, 0.0, 0.0],  # m0 cos t
            [k, -k, 0.0, k, -k, 0.0, 0.0, 0.0],  # m1 sin t
            [0.0, 0.0, -k, 0.0, 0.0, -k, 0.0, 0.0],  # m0
            [a, -a, 0.0, a, -a, 0.0, 0.0, 0.0],  # m1
            [-g, -g, -g, tip, tip, tip, -g, -(g + PALM_DEPTH_M)],  # m2
            [0.0] * 6 + [-PALM_RADIUS_M, -PALM_RADIUS_M],  # hypot(m0, m1)
        ]
    )
    at_pre_grasp = at_grasp.copy()
    at_pre_grasp[4] -= PRE_GRASP_DISTANCE_M
    return np.concatenate([at_grasp, at_pre_grasp], axis=1)


HEIGHT_COEFFICIENTS = _height_coefficients()

OUTER_LEFT = np.repeat(np.eye(4), 4, axis=1)
"""(4, 16): `q @ OUTER_LEFT` is `q_k` in column `4 k + l` ..."""
OUTER_RIGHT = np.tile(np.eye(4), (1, 4))
"""... and `q @ OUTER_RIGHT` is `q_l`: their product is `q (x) q`, flattened."""


def _columns(rows: list[int], width: int = 8, repeat: int = 1) -> FloatArray:
    """(width, len(rows) * repeat): a row vector times it picks those entries (each
    `repeat` times, side by side)."""
    out = np.zeros((width, len(rows)))
    out[rows, range(len(rows))] = 1.0
    return np.tile(out, (1, repeat))


PICK_POSITION = _columns([0, 1, 2])
PICK_QUATERNION = _columns([3, 4, 5, 6])
PICK_SPREAD = _columns([7])
PICK_QW4 = _columns([6], repeat=4)
"""qw in four columns, beside the quaternion: no broadcasting (a slow path in onnxruntime)."""
SUM_Q4 = np.zeros((8, 4))
SUM_Q4[3:7, :] = 1.0
"""The squared row times it: the quaternion's squared norm, in four columns."""
SUM_Q1 = SUM_Q4[:, :1].copy()
PICK_M01 = _columns([0, 1], width=3)
SPREAD_PHASE = np.array([[math.pi / 2, 0.0]])
"""`sin(theta + SPREAD_PHASE)` is `[cos theta, sin theta]`."""

FEATURES = HEIGHT_COEFFICIENTS.shape[0] + 8
"""The features of the heights' product: the six above, then the raw decoded row."""


@dataclass(frozen=True)
class TableTerms:
    """What the graph needs of one table plane, computed once per plane (`table_terms`)."""

    plane32: NDArray[np.float32]
    """(1, 4) the plane as the decoder takes it."""
    to_m: FloatArray
    """(16, 3): `(q (x) q) @ to_m` is `m = R^T n`, the normal in F_grip."""
    heights: FloatArray
    """(FEATURES, 16): the features times this, plus `offset`, are the test points' heights;
    the rows for the raw decoded row hold `n` against the position (the centre's height) and
    zeros, which turn any non-finite entry into a NaN height."""
    offset: FloatArray
    """(1, 16): the plane's `d` in every column."""
    _planes: list[NDArray[np.float32]] = field(default_factory=list, repr=False, compare=False)

    def planes(self, count: int) -> NDArray[np.float32]:
        """The decoder's `plane` input: `count` rows of `plane32`, a view of a buffer kept
        for the next call (filling rows costs more than the graph's own broadcast)."""
        held = self._planes[0] if self._planes else None
        if held is None or held.shape[0] < count:
            rows = max(count, 2 * held.shape[0] if held is not None else 64)
            held = np.ascontiguousarray(np.broadcast_to(self.plane32, (rows, 4)))
            held.setflags(write=False)
            self._planes[:] = [held]
        return held[:count]


def table_terms(plane: FloatArray) -> TableTerms:
    """The `TableTerms` of `[a, b, c, d]` (unit normal, F_obj)."""
    table = np.asarray(plane, dtype=np.float64).reshape(4)
    normal = table[:3]
    on_raw = np.zeros((8, 16))
    on_raw[:3, :] = normal[:, None]
    return TableTerms(
        plane32=table.astype(np.float32).reshape(1, 4),
        to_m=(normal @ NORMAL_MATRIX).reshape(16, 3),
        heights=np.concatenate([HEIGHT_COEFFICIENTS, on_raw]),
        offset=np.full((1, 16), table[3]),
    )


def canonical_grasps(raw: FloatArray) -> tuple[FloatArray, NDArray[np.bool_]]:
    """The numpy form of the graph's first step: decoded rows made canonical (unit
    quaternion with `qw >= 0`, spread in [0, pi/2]), and which rows are usable (finite,
    quaternion at least MIN_QUATERNION_NORM long). The registry checks the graph against it
    at warm-up."""
    grasps = np.array(raw, dtype=np.float64)
    q = grasps[:, 3:7]
    norms2 = np.einsum("ij,ij->i", q, q)
    usable = np.isfinite(grasps.sum(axis=1)) & (norms2 >= MIN_QUATERNION_NORM**2)
    scale = np.where(q[:, 3] < 0.0, -1.0, 1.0) / np.sqrt(np.where(usable, norms2, 1.0))
    q *= scale[:, None]
    np.clip(grasps[:, 7], *SPREAD_RANGE_RAD, out=grasps[:, 7])
    return grasps, usable


class PipelineError(ValueError):
    """The decoder graph cannot be composed (inputs, outputs or opset not as expected)."""


def compose(decoder: bytes | Any) -> bytes:
    """The pipeline graph (module docstring) around `decoder` (ONNX bytes or a ModelProto
    with inputs `z (N, n)`, `plane (N, 4)` float32 and output `grasp (N, 8)`), serialised."""
    import onnx
    from onnx import TensorProto, helper, numpy_helper
    from onnx import compose as onnx_compose

    model = onnx.load_from_string(decoder) if isinstance(decoder, bytes) else decoder
    opset = next((o.version for o in model.opset_import if o.domain in ("", "ai.onnx")), 0)
    if opset < MIN_OPSET:
        raise PipelineError(f"the decoder's opset is {opset}; the pipeline needs {MIN_OPSET}+")
    inputs = sorted(i.name for i in model.graph.input)
    outputs = [o.name for o in model.graph.output]
    if inputs != sorted(DECODER_INPUTS) or DECODER_OUTPUT not in outputs:
        raise PipelineError(
            f"a decoder takes inputs {DECODER_INPUTS} and gives {DECODER_OUTPUT!r}; this graph "
            f"takes {inputs} and gives {outputs}"
        )
    z_info = next(i for i in model.graph.input if i.name == "z")
    latent = _latent_dim(z_info)
    batch = z_info.type.tensor_type.shape.dim[0].dim_param or "N"
    decoder_graph = onnx_compose.add_prefix(model, PREFIX).graph

    nodes: list[Any] = []
    constants: list[Any] = []

    def const(name: str, value: Any, dtype: Any = np.float64) -> str:
        constants.append(numpy_helper.from_array(np.asarray(value, dtype=dtype), f"c/{name}"))
        return f"c/{name}"

    def node(op: str, inputs: list[str], output: str, **attributes: Any) -> str:
        nodes.append(helper.make_node(op, inputs, [output], name=output, **attributes))
        return output

    axis1 = const("axis1", [1], np.int64)

    def reduce(op: str, x: str, name: str, keepdims: int = 1) -> str:
        """`op` over axis 1 (its axes became an input of every Reduce op at 18)."""
        if opset >= 18:
            return node(op, [x, axis1], name, keepdims=keepdims)
        return node(op, [x], name, axes=[1], keepdims=keepdims)

    # The decoder, on the caller's z and plane rows.
    node("Identity", ["z"], f"{PREFIX}z")
    node("Identity", ["plane"], f"{PREFIX}plane")
    nodes.extend(decoder_graph.node)
    constants.extend(decoder_graph.initializer)

    # Canonical grasps (`canonical_grasps`), in float64. Columns are picked by products
    # with constant selections, and per-row factors come in as many columns as they scale:
    # in onnxruntime a small matrix product costs less than a Split or a broadcast.
    raw = node("Cast", [f"{PREFIX}{DECODER_OUTPUT}"], "raw", to=TensorProto.DOUBLE)
    squared = node("Mul", [raw, raw], "raw_squared")
    position = node("MatMul", [raw, const("pick_position", PICK_POSITION)], "position")
    q_raw = node("MatMul", [raw, const("pick_quaternion", PICK_QUATERNION)], "q_raw")
    norm4 = node("Sqrt", [node("MatMul", [squared, const("sum_q4", SUM_Q4)], "q_norm2_4")],
                 "q_norm_4")
    # sign(sign(qw) + 1/2) is -1 for qw < 0 and 1 otherwise (qw = 0 included).
    qw4 = node("MatMul", [raw, const("pick_qw4", PICK_QW4)], "qw_4")
    sign = node("Sign", [node("Add", [node("Sign", [qw4], "qw_sign"), const("half", 0.5)],
                              "qw_sign_shifted")], "sign")
    q = node("Mul", [q_raw, node("Div", [sign, norm4], "q_scale")], "q")
    spread = node("Clip", [node("MatMul", [raw, const("pick_spread", PICK_SPREAD)],
                                "spread_raw"),
                           const("spread/low", SPREAD_RANGE_RAD[0]),
                           const("spread/high", SPREAD_RANGE_RAD[1])], "spread")
    # 0, or NaN when the quaternion is shorter than MIN_QUATERNION_NORM: added to the spread
    # that the clearance reads, it fails the row there.
    norm2 = node("MatMul", [squared, const("sum_q1", SUM_Q1)], "q_norm2")
    too_short = node("Mul", [node("Sqrt", [node("Sub", [norm2, const(
        "min_norm2", MIN_QUATERNION_NORM**2)], "q_norm2_margin")], "q_norm_margin"),
                             const("zero", 0.0)], "too_short")
    spread_checked = node("Add", [spread, too_short], "spread_checked")

    # The approach axis and m = R^T n from q (x) q, the outer product as two selections.
    outer = node("Mul", [node("MatMul", [q, const("outer_k", OUTER_LEFT)], "q_k"),
                         node("MatMul", [q, const("outer_l", OUTER_RIGHT)], "q_l")], "q_outer")
    approach = node("MatMul", [outer, const("approach_matrix", APPROACH_MATRIX)], "approach")
    m = node("MatMul", [outer, "to_m"], "m")
    m01 = node("MatMul", [m, const("pick_m01", PICK_M01)], "m01")
    back = node("Mul", [approach, const("pre_grasp", PRE_GRASP_DISTANCE_M)], "back_off")
    pre_grasp = node("Sub", [position, back], "pre_grasp")

    # The clearance (`grasp.clearance.table_clearance_m`): every point's height, lowest.
    trig = node("Sin", [node("Gemm", [spread_checked, const("ones_1x2", [[1.0, 1.0]]),
                                      const("phase", SPREAD_PHASE)], "phased")], "cos_sin")
    tilt = node("Sqrt", [reduce("ReduceSumSquare", m01, "m01_norm2")], "m01_norm")
    features = node("Concat", [node("Mul", [m01, trig], "m01_trig"), m, tilt, raw],
                    "features", axis=1)
    heights = node("Gemm", [features, "heights", "offset"], "point_heights")
    lowest = reduce("ReduceMin", heights, "lowest", keepdims=0)
    node("Greater", [lowest, const("margin", 0.0)], "clear")
    node("Concat", [position, q, spread, pre_grasp, approach], "grasps", axis=1)

    graph = helper.make_graph(
        nodes,
        "hgg_sampling_pipeline",
        [
            helper.make_tensor_value_info("z", TensorProto.FLOAT, [batch, latent]),
            helper.make_tensor_value_info("plane", TensorProto.FLOAT, [batch, 4]),
            helper.make_tensor_value_info("to_m", TensorProto.DOUBLE, [16, 3]),
            helper.make_tensor_value_info("heights", TensorProto.DOUBLE, [FEATURES, 16]),
            helper.make_tensor_value_info("offset", TensorProto.DOUBLE, [1, 16]),
        ],
        [
            helper.make_tensor_value_info("grasps", TensorProto.DOUBLE, [batch, COLUMNS]),
            helper.make_tensor_value_info("clear", TensorProto.BOOL, [batch]),
        ],
        initializer=constants,
    )
    composed = helper.make_model(
        graph,
        opset_imports=list(model.opset_import),
        ir_version=model.ir_version,
        producer_name="hgg-grasp-service pipeline",
    )
    onnx.checker.check_model(composed)
    return bytes(composed.SerializeToString())


def _latent_dim(info: Any) -> int | str:
    dim = info.type.tensor_type.shape.dim
    if len(dim) != 2:
        raise PipelineError(f"the decoder's z must be (N, n), it has {len(dim)} axes")
    return int(dim[1].dim_value) if dim[1].HasField("dim_value") else (dim[1].dim_param or "n")


def run(
    session: Any, z: NDArray[np.float32], terms: TableTerms
) -> tuple[FloatArray, NDArray[np.bool_]]:
    """`(grasps (N, 14), clear (N,))` of the pipeline `session` for latents `z` on the table
    of `terms`."""
    grasps, clear = session.run(
        OUTPUTS,
        {
            "z": z,
            "plane": terms.planes(z.shape[0]),
            "to_m": terms.to_m,
            "heights": terms.heights,
            "offset": terms.offset,
        },
    )
    return grasps, clear

