"""Critic refinement checked by the trial: refine, measure, refit the critic, refine again.

One refinement (`training.refine`) pushes the prior's samples towards what the critic scores
well, and a critic fitted on other grasps overrates some of the ones it is pushed to: on the
bent pipe, refinements that differed only in their seeds gave 0.76, 0.635 and 0.535 raw
success (200 samples through the trial). So each round here refines the trained model afresh
and then asks the trial: `samples` prior samples of the candidate, spread evenly over the
stable poses, run through the full trial. Their outcomes are the candidate's measured share
and become labelled trials of the next round's critic, which so learns where the last
candidate went wrong. The kept candidate is the one with the highest measured share among
those that pass the reconstruction gates of `training.gates` (the best share when none
does). Coverage and novelty are recorded too, over all `samples`: with more samples than an
evaluation's 200, coverage reads higher than its, so `coverage_200` is also recorded, the
mean coverage of consecutive slices of 200 (what `evaluate --samples 200` would read).

The measuring latents are drawn from their own seed (`seed_offset` + round), never the
evaluation's, so `python -m training evaluate` still measures the kept decoder on samples it
was not chosen on.
"""

from __future__ import annotations

import copy
import logging
import time
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, replace
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from grasp.objects import ObjectModel
from training.dataset import PrimitiveSet
from training.evaluate import (
    INVALID_GRASP,
    coverage_and_novelty,
    evaluation_poses,
    grasp_trial_outcomes,
)
from training.evaluator import EvaluatorConfig
from training.gates import GateConfig, default_gate_config, reconstruction_checks
from training.outcomes import SAMPLE, LabelledSet, combine, labelled_from_arrays
from training.refine import RefineConfig, fit_critic, refine
from training.train import TrainResult

if TYPE_CHECKING:
    from sim_worker.trial import TrialOutcome

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class MiningConfig:
    rounds: int = 3
    """Refinements after the first, each with a critic that also knows the trials of the
    candidates before it."""
    samples: int = 600
    """Prior samples of each candidate through the trial (one grasp is 1/600 of its share)."""
    workers: int = 1
    seed_offset: int = 1000
    """The measuring latents of round r come from seed `seed_offset + r`."""


def default_mining_config() -> MiningConfig:
    return MiningConfig()


@dataclass(frozen=True)
class Measured:
    """One candidate as the trial saw it."""

    round: int
    share: float
    passed_gates: bool


def choose(candidates: Sequence[Measured]) -> Measured:
    """The candidate with the highest share among those passing the gates, or among all when
    none does; the earliest on a tie."""
    if not candidates:
        raise ValueError("no candidates to choose from")
    pool = [c for c in candidates if c.passed_gates] or list(candidates)
    return max(pool, key=lambda c: (c.share, -c.round))


@torch.no_grad()
def prior_samples(
    result: TrainResult, obj: ObjectModel, n: int, seed: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """`n` grasps decoded from z ~ N(0, I) (seeded), evenly over the object's stable poses:
    their poses `(n,)`, planes `(n, 4)` and canonical grasps `(n, 8)` in physical units."""
    poses = evaluation_poses(obj, n)
    planes = np.array([obj.stable_pose(int(k)).plane for k in poses], dtype=np.float64)
    generator = torch.Generator().manual_seed(seed)
    z = torch.randn(n, result.model_args.latent_size, generator=generator)
    model_planes = torch.tensor(result.normalizer.planes_to_model(planes), dtype=torch.float32)
    result.model.eval()
    decoded = result.model.decode(z, model_planes).numpy()
    return poses, planes, result.normalizer.grasps_from_model(decoded)


@dataclass(frozen=True)
class MinedRound:
    """What one round's trials gave, handed to `refine_with_mining`'s `on_round`."""

    round: int
    trials: LabelledSet
    """This round's prior samples and their labels."""
    outcomes: tuple[TrialOutcome | None, ...]
    """Their full trial records, in the same order (None for a grasp that is not valid)."""
    so_far: LabelledSet
    """Every round's trials up to this one (what `--save-mined` keeps)."""


def measure(
    result: TrainResult, obj: ObjectModel, samples: int, seed: int, workers: int, progress: bool
) -> tuple[LabelledSet, tuple[TrialOutcome | None, ...]]:
    """`samples` prior samples of `result` through the full trial: labelled, and with their
    full outcome records."""
    poses, planes, grasps = prior_samples(result, obj, samples, seed)
    outcomes = tuple(grasp_trial_outcomes(obj, poses, grasps, processes=workers, progress=progress))
    reasons = [INVALID_GRASP if o is None else o.reason for o in outcomes]
    labelled = labelled_from_arrays(
        grasps,
        planes,
        [reason == "success" for reason in reasons],
        stable_poses=poses,
        origins=[SAMPLE] * samples,
        reasons=reasons,
        source=f"prior samples, seed {seed}",
    )
    return labelled, outcomes


EVALUATION_SAMPLES = 200
"""The sample count of `python -m training evaluate` (its default), for `coverage_200`."""


def _sliced_coverage(outcome: LabelledSet, primitives: PrimitiveSet, size: int) -> float | None:
    """Mean coverage of the consecutive slices of `size` trials (None when fewer)."""
    slices = len(outcome) // size
    if slices == 0:
        return None
    values = []
    for k in range(slices):
        part = slice(k * size, (k + 1) * size)
        ok = outcome.success[part]
        grasps, poses = outcome.grasps[part][ok], outcome.stable_poses[part][ok]
        values.append(coverage_and_novelty(grasps, poses, primitives)[0])
    return float(np.mean(values))


def refine_with_mining(
    base: TrainResult,
    primitives: PrimitiveSet,
    obj: ObjectModel,
    trials: LabelledSet,
    evaluator_config: EvaluatorConfig,
    refine_config: RefineConfig,
    mining: MiningConfig | None = None,
    *,
    reduction: str = "min",
    gates: GateConfig | None = None,
    critic_info: dict[str, Any] | None = None,
    on_round: Callable[[MinedRound], None] | None = None,
    progress: bool = False,
) -> tuple[TrainResult, LabelledSet]:
    """`mining.rounds + 1` refinements of `base` (left as it is), each measured by the trial
    (module doc); the kept one, its refinement record holding every round under `mining`,
    and the trials the rounds ran (labelled, for the next critic). `on_round` gets each
    round's trials with their records and the trials run so far (`MinedRound`), as soon as
    the round has run: a caller keeps them even should a later round fail."""
    mining = mining or default_mining_config()
    gates = gates or default_gate_config()
    if mining.rounds < 0 or mining.samples < 1 or mining.workers < 1:
        raise ValueError("rounds >= 0, samples >= 1 and workers >= 1")
    started = time.perf_counter()
    planes = [pose.plane for pose in obj.stable_poses]
    mined: list[LabelledSet] = []
    rounds: list[dict[str, Any]] = []
    measured: list[Measured] = []
    kept: TrainResult | None = None
    for r in range(mining.rounds + 1):
        labelled = combine([trials, *mined], source=trials.source)
        critic, info = fit_critic(labelled, obj, evaluator_config, reduction)
        candidate = refine(
            copy.deepcopy(base),
            primitives,
            critic,
            planes,
            replace(refine_config, seed=refine_config.seed + r),
            critic_info={**(critic_info or {}), **info},
            progress=progress,
        )
        seed = mining.seed_offset + r
        outcome, records = measure(candidate, obj, mining.samples, seed, mining.workers, progress)
        mined.append(outcome)
        if on_round is not None:
            so_far = combine(mined, source="mined prior samples")
            on_round(MinedRound(r, outcome, records, so_far))
        passed = all(check.passed for check in reconstruction_checks(candidate.metrics, gates))
        this = Measured(r, round(outcome.positive_rate, 4), passed)
        measured.append(this)
        ok = outcome.success
        coverage, novelty = coverage_and_novelty(
            outcome.grasps[ok], outcome.stable_poses[ok], primitives
        )
        coverage_200 = _sliced_coverage(outcome, primitives, EVALUATION_SAMPLES)
        assert candidate.refinement is not None
        rounds.append(
            {
                "round": r,
                "success_share": this.share,
                "coverage": round(coverage, 4),
                "coverage_200": None if coverage_200 is None else round(coverage_200, 4),
                "novelty_mm": None if novelty is None else round(novelty, 2),
                "trials": len(outcome),
                "reasons": dict(sorted(Counter(outcome.reasons).items())),
                "latent_seed": seed,
                "pos_err_m": candidate.metrics["pos_err_m"],
                "ori_err_deg": candidate.metrics["ori_err_deg"],
                "passed_gates": passed,
                "critic": info,
                "critic_score_after": candidate.refinement["critic_score_after"],
            }
        )
        logger.info(
            "round %d: %d of %d prior samples succeeded (%.3f), %.2f mm, %.2f deg%s",
            r, outcome.positives, len(outcome), this.share,
            candidate.metrics["pos_err_m"] * 1000.0, candidate.metrics["ori_err_deg"],
            "" if passed else " (fails the reconstruction gates)",
        )  # fmt: skip
        if choose(measured) is this:
            kept = candidate
    best = choose(measured)
    assert kept is not None and kept.refinement is not None
    if not best.passed_gates:
        logger.warning("no refinement passed the reconstruction gates; kept the best share")
    seconds = time.perf_counter() - started
    record = {
        **kept.refinement,
        "mining": {
            **asdict(mining),
            "chosen_round": best.round,
            "chosen_passed_gates": best.passed_gates,
            "gates": asdict(gates),
            "rounds_run": rounds,
            "seconds": round(seconds, 2),
        },
    }
    kept = replace(
        kept,
        refinement=record,
        checkpoint={**kept.checkpoint, "refinement": record},
        train_seconds=base.train_seconds + seconds,
    )
    return kept, combine(mined, source="mined prior samples")
