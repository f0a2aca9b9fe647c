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

Without scores (no evaluator) `select` keeps the first n in the sampler's order: unranked.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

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
            out.append(
                f"{self.near_copies} grasps are near-copies of better ones (not enough distinct "
                "candidates)"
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
) -> Selection:
    """Choose up to `n` of the `(N, 8)` canonical `grasps` by `scores` (see the module doc).

    `fill=False` returns only distinct grasps, possibly fewer than n.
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

    position = arr[order, :3]
    q = arr[order, 3:7]
    spread = arr[order, 7]
    cos_half = math.cos(math.radians(min_angle_deg) / 2.0)
    max_spread = math.radians(min_angle_deg)
    taken: list[int] = []
    skipped = np.zeros(order.size, dtype=bool)
    alive = np.arange(order.size)
    while alive.size and len(taken) < n:
        i, rest = int(alive[0]), alive[1:]
        taken.append(i)
        near = (
            (np.linalg.norm(position[rest] - position[i], axis=1) < min_distance_m)
            & (np.abs(q[rest] @ q[i]) > cos_half)
            & (np.abs(spread[rest] - spread[i]) < max_spread)
        )
        skipped[rest[near]] = True
        alive = rest[~near]
    picks = list(taken)
    near_copies = 0
    if fill and len(picks) < n:
        extra = np.flatnonzero(skipped)[: n - len(picks)]
        picks += extra.tolist()
        near_copies = int(extra.size)
    indices = order[np.asarray(picks, dtype=np.int64)] if picks else np.empty(0, np.int64)
    return Selection(indices.astype(np.int64), n, total, below, near_copies, True)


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


def check_evaluator(session: Any, planes: list[FloatArray]) -> None:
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
