"""Critic refinement: fine-tune a trained HGG so that its prior samples succeed more often.

The paper stops at the VAE: grasps decoded from z ~ N(0, I) that land between two grasp
types fail (on our trial, the first pulley decoder's raw samples succeeded 0.45 against 0.96 for its
decoded primitives). Refinement continues training the same model with one more term, the
critic's: a batch of latents drawn from the prior, decoded on the object's stable planes
and scored by a success evaluator (`training.evaluator`, fitted on labelled trials, frozen
here), adds `critic_weight x mean(relu(log(target_score) - log(score)))` to the loss. A
sample that already scores `target_score` costs nothing, so the term moves the prior's
mass out of the holes between grasp types without piling it on the single best one; the
paper's reconstruction and KL terms on the primitives stay, so the encoder-decoder still
reproduces every primitive (checked by the metrics of design.md section 8 afterwards).

The critic only judges what the simulator taught it: what counts is what the trial says of
the refined decoder's samples (`python -m training evaluate`), never the critic's own score.
A decoder pushed to please a critic finds the grasps the critic overrates; `EnsembleCritic`
with `"min"` scores a grasp by its most doubtful ensemble member, so only grasps all members
agree on score high (on the bent pipe, 200 raw samples through the trial, seed 0, weight
0.004: 0.655 with the members' mean, 0.76 with their minimum; README).
"""

from __future__ import annotations

import copy
import logging
import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, replace
from typing import Any

import numpy as np
import torch
from numpy.typing import ArrayLike
from tqdm import tqdm

from grasp.objects import ObjectModel
from training.dataset import Normalizer, PrimitiveSet
from training.evaluate import COVERAGE_ANGLE_DEG, COVERAGE_POSITION_M
from training.evaluator import CalibratedEvaluator, EvaluatorConfig, fit_evaluator
from training.model import HGG, hgg_loss
from training.outcomes import LabelledSet
from training.train import TrainResult, reconstruction_metrics
from training.verified import training_rows

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class RefineConfig:
    steps: int = 1500
    """Optimiser steps, each a primitive batch and a prior batch: about 8 ms on one core with
    a critic without the finger clearances, 28-30 ms with them on the pulley's 24 hulls
    (session 9's machine; 66-72 ms there before `finger_clearance_features` differentiated
    only the deciding plane of each finger point)."""
    critic_weight: float = 0.004
    """Weight of the critic term against the reconstruction (a sum of 8 MSEs of about 1e-3
    once trained). Measured on the pulley (200 raw samples through the trial, seed 0), with
    the members' mean and a critic without the finger clearances: 0.01 gave 0.855 success at
    4.05 mm; 0.003 gave 0.78 at 3.5 mm; 0.1 gave 0.855 too but 6.2 mm and coverage 0.35
    (the prior collapsed onto a few grasp types). With the members' minimum (the default
    critic of `train --critic-trials`) on the cinder block: 0.007 gave 0.67 at 1.89 deg,
    this default 0.695 at 1.44 deg (README)."""
    target_score: float = 0.9
    """Scores at or above this cost nothing."""
    prior_batch: int = 256
    primitive_batch: int = 45
    learning_rate: float = 1e-3
    """Peak of a cosine decay to zero: a tenth of training's, the model is already fit."""
    grad_clip: float = 1.0
    seed: int = 0
    log_interval: int = 250
    threads: int = 1
    coverage_weight: float = 0.0
    """Weight of the coverage term (`coverage_loss`): 0 leaves it out."""
    coverage_samples: int = 64
    """Prior samples decoded on each stable pose's plane for the coverage term, every step."""
    coverage_margin: float = 0.5
    """A primitive whose nearest prior sample lies within this share of the coverage
    tolerances (`coverage_loss`) costs nothing."""


def default_refine_config() -> RefineConfig:
    return RefineConfig()


def check_refine_config(config: RefineConfig) -> RefineConfig:
    """`config` if it can run, else `ValueError` saying what is out of range."""
    if config.steps < 1 or not config.critic_weight >= 0 or not 0 < config.target_score < 1:
        raise ValueError("refinement needs steps >= 1, critic_weight >= 0, 0 < target_score < 1")
    if not config.coverage_weight >= 0 or config.coverage_samples < 1:
        raise ValueError("refinement needs coverage_weight >= 0 and coverage_samples >= 1")
    if min(
        config.prior_batch, config.primitive_batch, config.threads, config.log_interval
    ) < 1 or not (config.learning_rate > 0 and config.grad_clip > 0):
        raise ValueError(
            "refinement needs prior_batch, primitive_batch, threads, log_interval >= 1 "
            "and a positive learning_rate and grad_clip"
        )
    return config


ENSEMBLE_REDUCTIONS = ("min", "mean")


class EnsembleCritic(torch.nn.Module):
    """A fitted success evaluator scoring with its members' minimum logit (`"min"`) or their
    mean (`"mean"`, what the served evaluator does), then its calibration: `grasp (N, 8)`,
    `plane (N, 4)` in physical units -> `score (N,)`."""

    def __init__(self, evaluator: CalibratedEvaluator, reduction: str = "min") -> None:
        super().__init__()
        if reduction not in ENSEMBLE_REDUCTIONS:
            raise ValueError(f"reduction must be one of {ENSEMBLE_REDUCTIONS}, got {reduction!r}")
        self.evaluator, self.reduction = evaluator, reduction

    def forward(self, grasp: torch.Tensor, plane: torch.Tensor) -> torch.Tensor:
        net = self.evaluator.net
        features = net.features(grasp, plane)
        logits = torch.stack([member(features)[:, 0] for member in net.members], dim=1)
        pooled = logits.amin(dim=1) if self.reduction == "min" else logits.mean(dim=1)
        return torch.sigmoid(self.evaluator.slope * pooled + self.evaluator.intercept)


def fit_critic(
    trials: LabelledSet,
    obj: ObjectModel,
    config: EvaluatorConfig,
    reduction: str = "min",
    on_epoch: Callable[[int, int], None] | None = None,
) -> tuple[EnsembleCritic, dict[str, Any]]:
    """A success evaluator fitted on `trials` of `obj` (with its hulls when `config` asks for
    the finger clearances), pooled by `reduction`, and what a refinement records of it.
    `EvaluatorError` when these trials cannot make one. `on_epoch` as `fit_evaluator`'s."""
    fitted = fit_evaluator(
        trials, config, centre=obj.center_of_mass, hulls=obj.hulls, on_epoch=on_epoch
    )
    info = {
        "ensemble": reduction,
        "trials": len(trials),
        "outcomes_sha256": fitted.outcomes_sha256,
        "finger_clearance": fitted.args.finger_clearance,
        "test_auc": fitted.metrics.get("auc"),
        "test_brier": fitted.metrics.get("brier"),
    }
    return EnsembleCritic(fitted.model, reduction), info


def critic_loss(scores: torch.Tensor, target_score: float) -> torch.Tensor:
    """`mean(relu(log(target) - log(score)))`: zero for samples scoring `target` or more."""
    return torch.relu(math.log(target_score) - torch.log(scores.clamp_min(1e-6))).mean()


COVERAGE_HALF_ANGLE_SIN2 = math.sin(math.radians(COVERAGE_ANGLE_DEG) / 2.0) ** 2
"""The coverage angle (`training.evaluate`, design.md section 8) as a scale of
`coverage_loss`: sin^2 of half the angle is `1 - <q1, q2>^2`."""


def coverage_loss(
    positions: torch.Tensor,
    quaternions: torch.Tensor,
    sample_poses: torch.Tensor,
    target_positions: torch.Tensor,
    target_quaternions: torch.Tensor,
    target_poses: torch.Tensor,
    margin: float,
) -> torch.Tensor:
    """`mean_i relu(min_j d_ij - margin)` over the primitives i, j over the prior samples of
    the same stable pose, `d = (|dp| / 2 cm)^2 + (1 - <q_i, q_j>^2) / sin^2(10 deg)`: d <= 1
    lies inside the coverage tolerances. Only each primitive's nearest sample is pulled (a
    one-sided Chamfer term), so the prior keeps some mass near every grasp the operator
    showed while the critic moves the rest."""
    distance = (
        torch.cdist(target_positions, positions).square() / COVERAGE_POSITION_M**2
        + (1.0 - (target_quaternions @ quaternions.T).square()) / COVERAGE_HALF_ANGLE_SIN2
    )
    other_pose = target_poses[:, None] != sample_poses[None, :]
    nearest = distance.masked_fill(other_pose, math.inf).amin(dim=1)
    return torch.relu(nearest - margin).mean()


@dataclass(frozen=True)
class CoverageTargets:
    """The fixed inputs of the coverage term: the primitives in physical units with their
    stable poses, and the planes (normalised, the decoder's condition) and poses of
    `samples` prior samples per stable pose."""

    positions: torch.Tensor
    quaternions: torch.Tensor
    poses: torch.Tensor
    sample_planes: torch.Tensor
    sample_poses: torch.Tensor

    @classmethod
    def of(cls, primitives: PrimitiveSet, normalizer: Normalizer, samples: int) -> CoverageTargets:
        pose_ids, first_rows = np.unique(primitives.stable_poses, return_index=True)
        planes = normalizer.planes_to_model(primitives.planes[first_rows])
        return cls(
            positions=torch.tensor(primitives.grasps[:, :3], dtype=torch.float32),
            quaternions=torch.nn.functional.normalize(
                torch.tensor(primitives.grasps[:, 3:7], dtype=torch.float32), dim=1
            ),
            poses=torch.tensor(primitives.stable_poses, dtype=torch.int64),
            sample_planes=torch.tensor(planes, dtype=torch.float32).repeat_interleave(
                samples, dim=0
            ),
            sample_poses=torch.tensor(pose_ids, dtype=torch.int64).repeat_interleave(samples),
        )

    def loss(
        self, model: HGG, normalizer: Normalizer, z: torch.Tensor, margin: float
    ) -> torch.Tensor:
        """`coverage_loss` of the latents `z` (one row per sample plane) decoded by `model`."""
        near = _physical(model.decode(z, self.sample_planes), normalizer)
        return coverage_loss(
            near[:, :3], near[:, 3:7], self.sample_poses,
            self.positions, self.quaternions, self.poses, margin,
        )  # fmt: skip


def refine(
    result: TrainResult,
    primitives: PrimitiveSet,
    critic: torch.nn.Module,
    stable_planes: ArrayLike,
    config: RefineConfig | None = None,
    *,
    critic_info: dict[str, Any] | None = None,
    progress: bool = False,
    on_step: Callable[[int, int], None] | None = None,
) -> TrainResult:
    """Fine-tune `result.model` in place with the critic term (module doc), the paper's
    terms on the `primitives` it was trained on, and prior samples on the object's
    `stable_planes` `(K, 4)` in F_obj; `critic(grasp (N, 8), plane (N, 4)) -> score (N,)`
    in physical units (`training.evaluator.CalibratedEvaluator`). Returns the result with
    its metrics measured again on the primitives, its checkpoint holding the refined weights
    and the refinement recorded (with `critic_info`, what the critic is, under `critic`).
    `on_step(done, steps)` is called after every optimiser step (progress for a job)."""
    config = check_refine_config(config or default_refine_config())
    planes = np.asarray(stable_planes, dtype=np.float64).reshape(-1, 4)
    if planes.shape[0] == 0:
        raise ValueError("refinement needs the object's stable planes")
    threads, deterministic = torch.get_num_threads(), torch.are_deterministic_algorithms_enabled()
    torch.set_num_threads(config.threads)
    torch.use_deterministic_algorithms(True)
    try:
        return _refine(
            result, primitives, critic, planes, config, critic_info or {}, progress, on_step
        )
    finally:
        torch.set_num_threads(threads)
        torch.use_deterministic_algorithms(deterministic)


def _refine(
    result: TrainResult,
    primitives: PrimitiveSet,
    critic: torch.nn.Module,
    planes: np.ndarray,
    config: RefineConfig,
    critic_info: dict[str, Any],
    progress: bool,
    on_step: Callable[[int, int], None] | None = None,
) -> TrainResult:
    started = time.perf_counter()
    model, normalizer = result.model, result.normalizer
    critic.eval()
    for parameter in critic.parameters():
        parameter.requires_grad_(False)
    # The rows it was trained on: the primitives, and its verified grasps beside them.
    trained_on = training_rows(primitives, result.verified)
    grasps = torch.tensor(normalizer.grasps_to_model(trained_on.grasps), dtype=torch.float32)
    row_planes = torch.tensor(normalizer.planes_to_model(trained_on.planes), dtype=torch.float32)
    physical_planes = torch.tensor(planes, dtype=torch.float32)
    model_planes = torch.tensor(normalizer.planes_to_model(planes), dtype=torch.float32)
    latent = result.model_args.latent_size
    beta = result.config.beta
    generator = torch.Generator().manual_seed(config.seed)
    optimizer = torch.optim.Adam(model.parameters(), lr=config.learning_rate, foreach=True)
    cover = (
        CoverageTargets.of(primitives, normalizer, config.coverage_samples)
        if config.coverage_weight > 0
        else None
    )
    before = critic_score(result, critic, planes, samples=1024, seed=config.seed)
    logger.info(
        "refining with the critic: %d steps, weight %g, prior samples score %.3f on mean",
        config.steps, config.critic_weight, before,
    )  # fmt: skip

    bar = tqdm(range(config.steps), desc="refine", unit="step", disable=not progress)
    # the last step's, for the log
    reconstruction = kl = critic_term = coverage_term = torch.zeros(())
    for step in bar:
        lr = 0.5 * config.learning_rate * (1.0 + math.cos(math.pi * step / config.steps))
        for group in optimizer.param_groups:
            group["lr"] = lr
        model.train()
        rows = torch.randint(0, grasps.shape[0], (config.primitive_batch,), generator=generator)
        noise = torch.randn(config.primitive_batch, latent, generator=generator)
        pred, mean, logvar = model(grasps[rows], row_planes[rows], noise)
        _, reconstruction, kl = hgg_loss(pred, grasps[rows], mean, logvar, beta)

        which = torch.randint(0, planes.shape[0], (config.prior_batch,), generator=generator)
        z = torch.randn(config.prior_batch, latent, generator=generator)
        physical = _physical(model.decode(z, model_planes[which]), normalizer)
        critic_term = critic_loss(critic(physical, physical_planes[which]), config.target_score)
        loss = reconstruction + beta * kl + config.critic_weight * critic_term
        if cover is not None:
            zc = torch.randn(cover.sample_planes.shape[0], latent, generator=generator)
            coverage_term = cover.loss(model, normalizer, zc, config.coverage_margin)
            loss = loss + config.coverage_weight * coverage_term
            coverage_term = coverage_term.detach()
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), config.grad_clip)
        optimizer.step()
        reconstruction, kl, critic_term = reconstruction.detach(), kl.detach(), critic_term.detach()
        if on_step is not None:
            on_step(step + 1, config.steps)
        if (step + 1) % config.log_interval == 0 or step + 1 == config.steps:
            bar.set_postfix(rec=f"{float(reconstruction):.4g}", critic=f"{float(critic_term):.3g}")
            logger.info(
                "step %d lr %.2e reconstruction %.5f kl %.3f critic %.4f coverage %.4f",
                step + 1, lr, float(reconstruction), float(kl), float(critic_term),
                float(coverage_term),
            )  # fmt: skip
    bar.close()
    model.eval()
    if not all(bool(torch.isfinite(p.detach()).all()) for p in model.parameters()):
        raise ValueError("refinement diverged: the weights are not finite")
    after = critic_score(result, critic, planes, samples=1024, seed=config.seed)
    metrics = {**result.metrics, **reconstruction_metrics(model, normalizer, primitives)}
    seconds = time.perf_counter() - started
    logger.info(
        "refined in %.1f s: prior samples score %.3f on mean (was %.3f)", seconds, after, before
    )
    record: dict[str, Any] = {
        **asdict(config),
        "critic_score_before": round(before, 4),
        "critic_score_after": round(after, 4),
        "seconds": round(seconds, 2),
        "critic": critic_info,
    }
    checkpoint = {
        **result.checkpoint,
        "model": copy.deepcopy(model.state_dict()),
        "refinement": record,
    }
    return replace(
        result,
        metrics=metrics,
        checkpoint=checkpoint,
        train_seconds=result.train_seconds + seconds,
        refinement=record,
    )


@torch.no_grad()
def critic_score(
    result: TrainResult,
    critic: torch.nn.Module,
    planes: np.ndarray,
    *,
    samples: int,
    seed: int,
) -> float:
    """Mean critic score of `samples` prior samples spread evenly over `planes`."""
    result.model.eval()
    generator = torch.Generator().manual_seed(seed + 1)
    which = torch.arange(samples) % planes.shape[0]
    z = torch.randn(samples, result.model_args.latent_size, generator=generator)
    normalizer = result.normalizer
    model_planes = torch.tensor(normalizer.planes_to_model(planes), dtype=torch.float32)[which]
    physical = _physical(result.model.decode(z, model_planes), normalizer)
    return float(critic(physical, torch.tensor(planes, dtype=torch.float32)[which]).mean())


def _physical(decoded: torch.Tensor, normalizer: Normalizer) -> torch.Tensor:
    """The decoder's normalised grasps in physical units, differentiably: the normaliser's
    inverse (`Normalizer.grasps_from_model`) without its clip and sign choice, which the
    decoder's sigmoid and the critic's sign-invariant features make unnecessary."""
    low = torch.tensor(normalizer.position_low, dtype=torch.float32)
    span = torch.tensor(normalizer.position_span, dtype=torch.float32)
    position = low + decoded[:, 0:3] * span
    return torch.cat([position, decoded[:, 3:7], decoded[:, 7:8] * normalizer.spread_scale], 1)
