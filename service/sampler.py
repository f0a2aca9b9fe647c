"""Sampling grasps from an object's active decoder (design.md sections 1 and 9).

1. The table plane: the object's stored plane of `stable_pose`, or `table_plane` normalised
   by `grasp.plane` (a zero or non-finite normal is a 422); a given plane that matches a
   stable pose is reported as that pose, and both may be given when they agree.
2. `z ~ N(0, I)` from `numpy.random.default_rng(seed)`: the same seed, model and request
   give the same grasps.
3. Decode, then make every grasp canonical (unit quaternion, `qw >= 0`, spread clamped to
   [0, pi/2]).
4. Drop grasps whose open hand goes through the table at the grasp or pre-grasp pose
   (`grasp.clearance`). The first round decodes `oversample * n`; later rounds size
   themselves on the pass rate seen so far, up to `max_rounds`; then whatever passed is
   returned, and the result says how many were asked for and why fewer came back.
5. Ranking: with a `scorer` (the object's evaluator, `service.ranking.evaluator_scorer`)
   the rounds collect `rank_oversample * n` candidates instead of n, every one is scored,
   and `service.ranking.select` keeps the best n that reach `min_score`, passing over
   near-copies of better ones (`min_distance_m`, `min_angle_deg`). Without one, grasps are
   returned in decoding order with `score` None and `ranked` False.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Callable, Mapping
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from grasp.clearance import approach_axes, clears_table
from grasp.gripper import PRE_GRASP_DISTANCE_M, SPREAD_RANGE_RAD
from grasp.plane import PlaneError, normalize_plane, planes_close
from service.errors import BadPlane, InvalidInput, UnknownStablePose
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


@dataclass(frozen=True)
class SamplerConfig:
    oversample: float = 1.5
    max_rounds: int = 4
    rank_oversample: float = 4.0
    """With an evaluator, candidates scored per grasp returned (the ranking's choice)."""
    min_distance_m: float = DEFAULT_MIN_DISTANCE_M
    min_angle_deg: float = DEFAULT_MIN_ANGLE_DEG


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
    grasps: FloatArray
    """`(k, 8)` canonical grasps, k <= requested."""
    pre_grasp_positions: FloatArray
    approaches: FloatArray
    scores: FloatArray | None
    table: TablePlane
    requested: int
    decoded: int
    rounds: int
    detail: str | None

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
) -> TablePlane:
    """The table of a request: `stable_pose`, `table_plane`, or both when they agree.

    Errors name the field, after `field_prefix` (`"primitives[3]."`).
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


_RNGS = threading.local()


def _unseeded_rng() -> np.random.Generator:
    """This thread's generator for requests without a seed: seeding a new one from the OS
    on every request costs more than drawing the latents (a Generator is not thread-safe,
    hence one per thread)."""
    rng: np.random.Generator | None = getattr(_RNGS, "rng", None)
    if rng is None:
        rng = _RNGS.rng = np.random.default_rng()
    return rng


def canonical_grasps(raw: FloatArray) -> tuple[FloatArray, NDArray[np.bool_]]:
    """Decoded rows made canonical, and which rows are usable (finite, non-zero quaternion).

    The decoder already normalises its quaternions in float32; doing it again in float64
    makes them unit to 1e-15 and fixes the sign convention whatever the graph does.
    """
    grasps = np.array(raw, dtype=np.float64)
    q = grasps[:, 3:7]
    norms = np.sqrt(np.einsum("ij,ij->i", q, q))
    # A row sum is finite exactly when every entry is (finite grasps do not overflow).
    usable = np.isfinite(grasps.sum(axis=1)) & (norms > 1e-6)
    # One multiply: normalise and flip to qw >= 0 (`grasp.quaternion.canonical`).
    scale = np.where(q[:, 3] < 0.0, -1.0, 1.0) / np.where(usable, norms, 1.0)
    q *= scale[:, None]
    np.clip(grasps[:, 7], *SPREAD_RANGE_RAD, out=grasps[:, 7])
    return grasps, usable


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
    rng = np.random.default_rng(seed) if seed is not None else _unseeded_rng()
    plane32 = table.plane.astype(np.float32)
    kept: list[FloatArray] = []
    n_kept = decoded = passed = rounds = 0
    target = n if scorer is None else max(n, math.ceil(n * config.rank_oversample))
    while n_kept < target and rounds < config.max_rounds:
        missing = target - n_kept
        if rounds == 0:
            batch = math.ceil(missing * config.oversample)
        else:
            rate = max(passed / decoded, MIN_PASS_RATE)
            batch = math.ceil(missing / rate * ROUND_MARGIN)
        batch = min(max(batch, missing), MAX_DECODE_BATCH)
        z = rng.standard_normal((batch, model.latent_size), dtype=np.float32)
        grasps, usable = canonical_grasps(model.decode(z, np.tile(plane32, (batch, 1))))
        good = grasps[usable & clears_table(grasps, table.plane)]
        kept.append(good)
        n_kept += good.shape[0]
        decoded += batch
        passed += good.shape[0]
        rounds += 1
    grasps = (kept[0] if len(kept) == 1 else np.concatenate(kept))[:target]
    notes: list[str] = []
    if grasps.shape[0] < n:
        notes.append(
            f"only {grasps.shape[0]} of {n} grasps cleared the table after {rounds} rounds "
            f"({decoded} decoded, {passed / max(decoded, 1):.0%} passed)"
        )

    scores: FloatArray | None = None
    if scorer is not None:
        candidate_scores = (
            np.asarray(scorer(grasps, table.plane), dtype=np.float64)
            if grasps.shape[0]
            else np.empty(0)
        )
        chosen = select(
            grasps,
            candidate_scores,
            n,
            min_score=min_score,
            min_distance_m=config.min_distance_m,
            min_angle_deg=config.min_angle_deg,
        )
        grasps, scores = grasps[chosen.indices], candidate_scores[chosen.indices]
        notes.extend(chosen.notes(min_score))
    elif min_score is not None:
        notes.append("min_score ignored: this object has no evaluator yet, grasps are unranked")

    approaches = approach_axes(grasps[:, 3:7])
    return SampleResult(
        grasps=grasps,
        pre_grasp_positions=grasps[:, :3] - PRE_GRASP_DISTANCE_M * approaches,
        approaches=approaches,
        scores=scores,
        table=table,
        requested=n,
        decoded=decoded,
        rounds=rounds,
        detail="; ".join(notes) or None,
    )
