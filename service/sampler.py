"""Sampling grasps from an object's active decoder (design.md sections 1 and 9).

1. The table plane: the object's stored plane of `stable_pose`, or `table_plane` normalised
   by `grasp.plane` (a zero or non-finite normal is a 422); a given plane that matches a
   stable pose is reported as that pose, and both may be given when they agree.
2. The latents: for a ranked request (step 5) on a stable pose whose primitives the
   decoder has anchors for (`service.anchors`), `anchor_share` of them are an anchor drawn
   uniformly plus `anchor_sigma * N(0, I)` (the decoder's own unless configured): around
   the grasps the decoder learned, not in the prior's holes between grasp types. The rest,
   all of them on other planes and all of an unranked request's (the paper's sampling, as
   before any evaluator), are `z ~ N(0, I)`. Draws come from
   `numpy.random.default_rng(seed)`: the same seed, model and request give the same
   grasps. Without a seed, they come from this thread's pool (`_LatentPool`): fresh draws
   for every request, drawn in bulk.
3. Decode, then make every grasp canonical (unit quaternion, `qw >= 0`, spread clamped to
   [0, pi/2]), and
4. drop grasps whose open hand goes through the table at the grasp or pre-grasp pose
   (`grasp.clearance`): steps 3 and 4, with the pre-grasp positions and approach axes, are
   ONE onnxruntime call of the model's pipeline graph (`service.pipeline`); numpy only
   keeps the rows that passed. The first round decodes `oversample * n` (prior latents) or
   `anchored_oversample * n` (around anchors, which nearly all clear); later rounds size
   themselves on the pass rate seen so far, up to `max_rounds`; then whatever passed is
   returned, and the result says how many were asked for and why fewer came back.
5. Ranking: with a `scorer` (the object's evaluator, `service.ranking.evaluator_scorer`)
   the rounds collect `rank_oversample * n` candidates instead of n, every one is scored,
   and `service.ranking.select` keeps the best n that reach `min_score`, passing over
   near-copies of better ones (`min_distance_m`, `min_angle_deg`), and first spreads them
   over the anchors (each one's best above `spread_min_score`, the anchors in an order
   drawn from the request's seed). Without one, grasps are
   returned in decoding order with `score` None and `ranked` False.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from grasp.plane import PlaneError, normalize_plane, planes_close
from service.errors import BadPlane, InvalidInput, UnknownStablePose
from service.pipeline import APPROACH_COLUMNS, PRE_GRASP_COLUMNS
from service.ranking import DEFAULT_MIN_ANGLE_DEG, DEFAULT_MIN_DISTANCE_M, select
from service.registry import LoadedModel

FloatArray = NDArray[np.float64]

Scorer = Callable[[FloatArray, FloatArray], FloatArray]
"""`(grasps (N, 8), plane (4,)) -> scores (N,)` in [0, 1], higher is better."""

MIN_PASS_RATE = 0.05
"""Later rounds assume at least this share passes, so one bad round cannot ask for a huge
batch; with a lower real rate the round cap ends the loop."""

ROUND_MARGIN = 1.25
"""Later rounds decode this much more than the pass rate says is needed."""

MAX_DECODE_BATCH = 8192
"""The largest batch decoded in one round (about 0.3 MB of latents and planes)."""

LATENT_POOL_SIZE = 1 << 16
"""Standard normals drawn at once for unseeded requests, per thread (256 kB of float32):
one draw serves about 900 requests of n = 32 with 3 latents."""


DEFAULT_ANCHOR_SHARE = 1.0
"""Measured on the pulley's first decoder (README): around its anchors with a standard
deviation of 0.05 its decoded grasps succeed 0.74 against 0.52 from the prior (0.58 with
0.2, 0.53 with 0.4); the successes cover 0.98 of its primitives at a median 4.3 mm from
the nearest."""


DEFAULT_SPREAD_MIN_SCORE = 0.8
"""Measured on the pulley's first decoder (README): its served grasps' coverage 0.62 best
first, 0.80 with this floor at 98.5 % success (0.83 at 97.5 % with 0.7, 0.75 at 98.5 %
with 0.9)."""

DEFAULT_DISTINCT_MIN_SCORE = 0.9
"""Measured on the cinder block (session 26, README "Grasps that work")."""


DEFAULT_ANCHORED_OVERSAMPLE = 1.1
"""Measured on the shipped decoders (4,096 draws per stable pose, anchors' own sigma): 0.96 to
1.0 of the draws around the anchors clear the table (the primitives do), against 0.87 to 1.0
from the prior. A first round of 1.5 times the candidates wasted a third of the decoding of
every ranked request; a short round is topped up by the next."""


@dataclass(frozen=True)
class SamplerConfig:
    oversample: float = 1.5
    """First round: decode this many times the rows wanted, for latents from the prior."""
    anchored_oversample: float = DEFAULT_ANCHORED_OVERSAMPLE
    """The same for latents drawn around anchors; with `anchor_share` between 0 and 1, the
    two mixed in that proportion."""
    max_rounds: int = 4
    rank_oversample: float = 8.0
    """With an evaluator, candidates scored per grasp returned (the ranking's choice)."""
    min_distance_m: float = DEFAULT_MIN_DISTANCE_M
    min_angle_deg: float = DEFAULT_MIN_ANGLE_DEG
    anchor_share: float = DEFAULT_ANCHOR_SHARE
    """Share of the latents drawn around the primitives' anchors (where there are any)."""
    anchor_sigma: float | None = None
    """Standard deviation of those draws around their anchor, in latent units; None: the
    decoder's own (`service.anchors.anchor_sigma`)."""
    spread_min_score: float | None = DEFAULT_SPREAD_MIN_SCORE
    """Ranked answers visit the anchors in a random order and take each one's best
    candidate scoring at least this first (`service.ranking`); None: best first only."""
    distinct_min_score: float | None = DEFAULT_DISTINCT_MIN_SCORE
    """Ranked answers fill with near-copies of grasps scoring at least this before they take
    candidates below it (`service.ranking`); None: distinct grasps first, whatever their
    score."""


def default_sampler_config() -> SamplerConfig:
    return SamplerConfig()


@dataclass(frozen=True)
class TablePlane:
    plane: FloatArray
    """`[a, b, c, d]`, unit normal, F_obj."""
    stable_pose: int | None
    """The stable pose this plane is (given, or matched), else None."""


@dataclass(frozen=True)
class SampleResult:
    rows: FloatArray
    """`(k, 14)`, k <= requested: the canonical grasp (8 columns), its pre-grasp position
    (3) and approach axis (3), as `service.pipeline` lays them out."""
    scores: FloatArray | None
    table: TablePlane
    requested: int
    decoded: int
    rounds: int
    detail: str | None

    @property
    def grasps(self) -> FloatArray:
        """`(k, 8)` canonical grasps `x y z qx qy qz qw theta`."""
        return self.rows[:, :8]

    @property
    def pre_grasp_positions(self) -> FloatArray:
        """`(k, 3)`: each grasp's origin PRE_GRASP_DISTANCE_M back along its approach axis."""
        return self.rows[:, PRE_GRASP_COLUMNS]

    @property
    def approaches(self) -> FloatArray:
        """`(k, 3)` unit approach axes (+z of F_grip in F_obj)."""
        return self.rows[:, APPROACH_COLUMNS]

    @property
    def ranked(self) -> bool:
        return self.scores is not None

    @property
    def complete(self) -> bool:
        return self.grasps.shape[0] == self.requested


def resolve_table(
    object_id: str,
    planes: Mapping[int, FloatArray],
    stable_pose: int | None,
    table_plane: list[float] | None,
    *,
    field_prefix: str = "",
    support: FloatArray | None = None,
) -> TablePlane:
    """The table of a request: `stable_pose`, `table_plane`, or both when they agree.

    A plane of no stable pose must be one the part can stand on: with `support` (points of
    the part, `F_obj`), its lowest point within `SUPPORT_TOLERANCE_M` of the plane, neither
    through the part nor under it. Errors name the field, after `field_prefix`
    (`"primitives[3]."`).
    """
    pose_field, plane_field = f"{field_prefix}stable_pose", f"{field_prefix}table_plane"
    if stable_pose is None and table_plane is None:
        raise InvalidInput(
            "give the table as stable_pose (an index of the object's stable poses) or as "
            "table_plane [a, b, c, d]",
            field=pose_field,
        )
    given: FloatArray | None = None
    if table_plane is not None:
        try:
            given = normalize_plane(table_plane)
        except PlaneError as exc:
            raise BadPlane(f"{plane_field}: {exc}", field=plane_field) from None
    if stable_pose is None:
        assert given is not None
        match = next((k for k, p in sorted(planes.items()) if planes_close(p, given)), None)
        if match is None and support is not None:
            _check_support(given, support, plane_field)
        return TablePlane(plane=given, stable_pose=match)
    stored = planes.get(stable_pose)
    if stored is None:
        known = ", ".join(str(k) for k in sorted(planes)) or "none"
        raise UnknownStablePose(
            f"object {object_id!r} has no stable pose {stable_pose} (it has {known})",
            field=pose_field,
        )
    if given is not None and not planes_close(stored, given):
        raise BadPlane(
            f"{plane_field} {np.round(given, 4).tolist()} is not the plane of stable pose "
            f"{stable_pose} ({np.round(stored, 4).tolist()}); give one of them",
            field=plane_field,
        )
    return TablePlane(plane=np.asarray(stored, dtype=np.float64), stable_pose=stable_pose)


SUPPORT_TOLERANCE_M = 0.005
"""How far the part's lowest point may lie from a requested table plane of no stable pose
(a plane a cell measured, with its error): farther below it, the plane cuts through the
part; farther above, the part floats over it (a plane in another frame, or of another
surface)."""


def _check_support(plane: FloatArray, support: FloatArray, field: str) -> None:
    heights = support @ plane[:3] + plane[3]
    lowest, highest = float(heights.min()), float(heights.max())
    if abs(lowest) <= SUPPORT_TOLERANCE_M:
        return
    if highest < 0:
        where = (
            f"has the part on the wrong side: it lies wholly on its far side "
            f"({-1000 * highest:.1f} to {-1000 * lowest:.1f} mm below it; is the normal "
            "pointing from the table into the part?)"
        )
    elif lowest < 0:
        where = f"cuts through the part (its lowest point is {-1000 * lowest:.1f} mm below it)"
    else:
        where = f"is {1000 * lowest:.1f} mm under the part, which does not touch it"
    raise BadPlane(
        f"{field} {np.round(plane, 4).tolist()} {where}: a table plane is the surface the "
        f"part rests on, in F_obj (within {1000 * SUPPORT_TOLERANCE_M:g} mm)",
        field=field,
    )


class _LatentPool:
    """Standard normals for requests without a seed, drawn LATENT_POOL_SIZE at a time from
    a generator seeded by the OS, and handed out in order: every request gets values no
    other request got. Seeding a generator costs more than drawing a request's latents, and
    one draw per request costs more than a slice; a Generator is not thread-safe, hence one
    pool per thread (`_unseeded_latents`)."""

    def __init__(self, rng: np.random.Generator | None = None) -> None:
        self._rng = rng or np.random.default_rng()
        self._values = np.empty(0, dtype=np.float32)
        self._next = 0

    def take(self, rows: int, columns: int) -> NDArray[np.float32]:
        count = rows * columns
        if count > LATENT_POOL_SIZE:
            return self._rng.standard_normal((rows, columns), dtype=np.float32)
        if self._next + count > self._values.shape[0]:
            self._values = self._rng.standard_normal(LATENT_POOL_SIZE, dtype=np.float32)
            self._next = 0
        start, self._next = self._next, self._next + count
        return self._values[start : self._next].reshape(rows, columns)

    @property
    def generator(self) -> np.random.Generator:
        """The pool's generator, for this thread's other unseeded draws."""
        return self._rng


_POOLS = threading.local()


def _pool() -> _LatentPool:
    pool: _LatentPool | None = getattr(_POOLS, "pool", None)
    if pool is None:
        pool = _POOLS.pool = _LatentPool()
    return pool


def _unseeded_latents(rows: int, columns: int) -> NDArray[np.float32]:
    return _pool().take(rows, columns)


def _latents(
    rows: int,
    latent_size: int,
    rng: np.random.Generator | None,
    anchors: NDArray[np.float32] | None,
    share: float,
    sigma: float,
) -> tuple[NDArray[np.float32], NDArray[np.int64]]:
    """`(rows, n)` latents of one decode round (the module doc's step 2) and the anchor each
    was drawn around (-1: the prior); `anchors` None: the prior only."""
    z = (
        rng.standard_normal((rows, latent_size), dtype=np.float32)
        if rng is not None
        else _unseeded_latents(rows, latent_size)
    )
    groups = np.full(rows, -1, dtype=np.int64)
    around = round(rows * share) if anchors is not None else 0
    if anchors is None or around == 0:
        return z, groups
    pick = (rng or _pool().generator).integers(0, anchors.shape[0], around)
    z = z.copy()  # the pool's slice is not ours to write
    z[:around] = anchors[pick] + np.float32(sigma) * z[:around]
    groups[:around] = pick
    return z, groups


def _joined(parts: list[NDArray[Any]], rows: int) -> NDArray[Any]:
    """The first `rows` rows of the rounds' `parts`, one after the other."""
    return (parts[0] if len(parts) == 1 else np.concatenate(parts))[:rows]


def sample(
    model: LoadedModel,
    table: TablePlane,
    n: int,
    *,
    seed: int | None = None,
    config: SamplerConfig | None = None,
    scorer: Scorer | None = None,
    min_score: float | None = None,
) -> SampleResult:
    """Up to `n` grasps of `model`'s object on `table` that clear it; see the module doc."""
    config = config or default_sampler_config()
    if n < 1:
        raise InvalidInput(f"n must be at least 1, got {n}", field="n")
    rng = np.random.default_rng(seed) if seed is not None else None
    terms = model.table_terms(table.plane)
    # Ranked requests on a stable pose with anchors draw around them (step 2).
    anchors = (
        model.anchors.get(table.stable_pose)
        if scorer is not None and table.stable_pose is not None
        else None
    )
    anchors = anchors if anchors is not None and anchors.shape[0] else None
    sigma = config.anchor_sigma if config.anchor_sigma is not None else model.anchor_sigma
    share = config.anchor_share if anchors is not None else 0.0
    first_oversample = share * config.anchored_oversample + (1.0 - share) * config.oversample
    kept: list[FloatArray] = []
    kept_groups: list[NDArray[np.int64]] = []
    n_kept = decoded = passed = rounds = 0
    target = n if scorer is None else max(n, math.ceil(n * config.rank_oversample))
    while n_kept < target and rounds < config.max_rounds:
        missing = target - n_kept
        if rounds == 0:
            batch = math.ceil(missing * first_oversample)
        else:
            rate = max(passed / decoded, MIN_PASS_RATE)
            batch = math.ceil(missing / rate * ROUND_MARGIN)
        batch = min(max(batch, missing), MAX_DECODE_BATCH)
        z, groups = _latents(batch, model.latent_size, rng, anchors, config.anchor_share, sigma)
        rows, clear = model.sample_rows(z, terms)
        good = rows[clear]
        kept.append(good)
        kept_groups.append(groups[clear])
        n_kept += good.shape[0]
        decoded += batch
        passed += good.shape[0]
        rounds += 1
    rows = _joined(kept, target)
    row_groups = _joined(kept_groups, target)
    notes: list[str] = []
    if rows.shape[0] < n:
        notes.append(
            f"only {rows.shape[0]} of {n} grasps cleared the table after {rounds} rounds "
            f"({decoded} decoded, {passed / max(decoded, 1):.0%} passed)"
        )
        pose = table.stable_pose
        if pose is not None and model.anchors and pose not in model.anchors:
            learnt = ", ".join(str(k) for k in sorted(model.anchors))
            notes.append(
                f"decoder version {model.version} learnt no grasp of stable pose {pose} (only "
                f"of {learnt}): add primitives of pose {pose} for the next training"
            )

    scores: FloatArray | None = None
    if scorer is not None:
        grasps = rows[:, :8]
        candidate_scores = (
            np.asarray(scorer(grasps, table.plane), dtype=np.float64)
            if grasps.shape[0]
            else np.empty(0)
        )
        group_order = (
            None
            if anchors is None or config.spread_min_score is None
            else (rng or _pool().generator).permutation(anchors.shape[0])
        )
        chosen = select(
            grasps,
            candidate_scores,
            n,
            min_score=min_score,
            min_distance_m=config.min_distance_m,
            min_angle_deg=config.min_angle_deg,
            groups=row_groups,
            group_order=group_order,
            spread_min_score=config.spread_min_score,
            distinct_min_score=config.distinct_min_score,
        )
        rows, scores = rows[chosen.indices], candidate_scores[chosen.indices]
        notes.extend(chosen.notes(min_score))
    elif min_score is not None:
        notes.append("min_score ignored: this object has no evaluator yet, grasps are unranked")

    return SampleResult(
        rows=rows,
        scores=scores,
        table=table,
        requested=n,
        decoded=decoded,
        rounds=rounds,
        detail="; ".join(notes) or None,
    )
