"""Training the HGG on one object's primitives: one flat loop, in the manner of nanoGPT.

`train(primitives, config)` fits the normaliser on the training split, trains with Adam
under a warm-up + cosine learning rate, evaluates the held-out split every
`eval_interval` epochs, keeps the best checkpoint and stops early after `patience` epochs
without improvement. Same data and seed -> same weights (one thread, deterministic
algorithms, seeded generators).
"""

from __future__ import annotations

import copy
import logging
import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from grasp import quaternion as quat
from training.dataset import Normalizer, PrimitiveSet, split_indices
from training.model import (
    DEFAULT_BETA,
    DEFAULT_LATENT_SIZE,
    DEFAULT_PARAM_COUNT,
    HGG,
    HGGArgs,
    args_for_param_count,
    hgg_loss,
    kl_per_latent,
    param_count,
)
from training.verified import VerifiedGrasps, training_rows

logger = logging.getLogger(__name__)


class TrainingError(RuntimeError):
    """Training could not produce a usable model (a diverged loss)."""


USED_LATENT_KL_NATS = 0.1
"""A latent is "used" when its mean KL over the training set exceeds this (design.md 8)."""


@dataclass(frozen=True)
class TrainConfig:
    latent_size: int = DEFAULT_LATENT_SIZE
    """The design's n = 3. The shipped demo decoders use n = 2 (`--latent 2`): measured on
    the bundled (robust) primitive sets, 200 prior samples each, the same config otherwise,
    n = 2 decodes more successful grasps (pulley 0.45 and 0.52 over seeds 0 and 1 against
    0.36 and 0.27; bent pipe 0.53 against 0.34; cinder block 0.50 against 0.46) at
    1.5-3.9 mm and 0.6-0.8 deg: with 135 primitives a 3-D N(0, I) leaves more of its mass
    between them, and those samples decode between grasp types. The trainer keeps the
    active version's latent size when it retrains an object."""
    beta: float = DEFAULT_BETA
    """The design's 5e-4; kept from the active version, like the latent size, by a retrain."""
    target_params: int = DEFAULT_PARAM_COUNT
    seed: int = 0
    max_epochs: int = 1500
    """The cost of training is optimiser steps (about 5 ms each on one core whatever the
    batch: per-operation overhead), so epochs x steps per epoch is the time budget: 1500 x 3
    steps is about 25 s for a 135-row set."""
    batch_size: int = 45
    """At most this many rows a step; an epoch is ceil(n / batch_size) near-equal batches
    (135 primitives, the bundled sets: 3 batches of 45)."""
    max_steps_per_epoch: int = 12
    """With verified grasps (`training.verified`: 2,000 rows and more) the batches grow
    instead, so that an epoch stays at most this many steps: 1500 x 12 steps is about 100 s.
    Measured on the bent pipe's verified set (`evaluate --samples 600 --seed 7`): 6 steps an
    epoch 3.94 mm and 67.5 %, 12 steps 3.44 mm and 70.5 % (primitives three times)."""
    learning_rate: float = 1e-2
    """Measured on the pulley at 3000 steps: 1e-2 reaches 5.0 mm / 1.1 deg, 3e-3 9.4 mm / 2.1."""
    min_learning_rate: float = 1e-4
    warmup_epochs: int = 30
    grad_clip: float = 1.0
    val_fraction: float = 0.0
    """Share of each (stable pose, grasp type) group held out for early stopping. 0: every
    primitive trains and the checkpoint is chosen, and stopped, on the training loss. With
    135 primitives of which many groups have only a few variants, holding 15 % out stopped
    the bundled sets near epoch 370 at 8-10 mm; the held-out split stays for larger sets."""
    eval_interval: int = 10
    patience: int = 600
    """Epochs without a better held-out (or, with no held-out split, training) loss before
    training stops."""
    log_interval: int = 250
    threads: int = 1


def default_train_config() -> TrainConfig:
    return TrainConfig()


def check_train_config(config: TrainConfig) -> TrainConfig:
    """`config` if it can train, else `ValueError` (the trainer checks its settings' overrides
    with it at start-up)."""
    if min(config.max_epochs, config.eval_interval, config.batch_size,
           config.max_steps_per_epoch) < 1:  # fmt: skip
        raise ValueError(
            "max_epochs, eval_interval, batch_size and max_steps_per_epoch must be >= 1"
        )
    return config


def learning_rate(epoch: int, config: TrainConfig) -> float:
    """Linear warm-up, then cosine decay to `min_learning_rate` at `max_epochs`."""
    if epoch < config.warmup_epochs:
        return config.learning_rate * (epoch + 1) / config.warmup_epochs
    span = max(1, config.max_epochs - config.warmup_epochs)
    progress = min(1.0, (epoch - config.warmup_epochs) / span)
    cosine = 0.5 * (1.0 + math.cos(math.pi * progress))
    return config.min_learning_rate + cosine * (config.learning_rate - config.min_learning_rate)


@dataclass
class TrainResult:
    model: HGG
    model_args: HGGArgs
    normalizer: Normalizer
    config: TrainConfig
    metrics: dict[str, Any]
    """`pos_err_m`, `ori_err_deg`, `used_latents`, `kl` on the training split, and the same
    reconstruction errors on the held-out split as `val_pos_err_m`, `val_ori_err_deg`."""
    checkpoint: dict[str, Any]
    epochs: int
    train_seconds: float
    primitives_sha256: str
    n_train: int
    n_val: int
    history: list[dict[str, float]] = field(default_factory=list)
    refinement: dict[str, Any] | None = None
    """`training.refine`'s record (config, critic and its scores) when the model was refined."""
    verified: VerifiedGrasps | None = None
    """The verified grasps it trained on beside the primitives (a refinement keeps them)."""

    @property
    def param_count(self) -> int:
        return param_count(self.model)


def _tensors(primitives: PrimitiveSet, normalizer: Normalizer) -> tuple[torch.Tensor, torch.Tensor]:
    grasps = torch.tensor(normalizer.grasps_to_model(primitives.grasps), dtype=torch.float32)
    planes = torch.tensor(normalizer.planes_to_model(primitives.planes), dtype=torch.float32)
    return grasps, planes


@torch.no_grad()
def evaluate_loss(model: HGG, grasps: torch.Tensor, planes: torch.Tensor, beta: float) -> float:
    """Deterministic loss (decoding the posterior mean) on a split."""
    if grasps.shape[0] == 0:
        return float("nan")
    model.eval()
    pred, mean, logvar = model(grasps, planes)
    total, _, _ = hgg_loss(pred, grasps, mean, logvar, beta)
    return float(total)


@torch.no_grad()
def reconstruction_metrics(
    model: HGG, normalizer: Normalizer, primitives: PrimitiveSet
) -> dict[str, Any]:
    """design.md section 8 metrics: decoder of the encoder's mean, in physical units."""
    model.eval()
    grasps, planes = _tensors(primitives, normalizer)
    pred, mean, logvar = model(grasps, planes)
    decoded = normalizer.grasps_from_model(pred.double().numpy())
    pos_err = np.linalg.norm(decoded[:, :3] - primitives.grasps[:, :3], axis=1)
    ori_err = np.degrees(quat.angle_between(decoded[:, 3:7], primitives.grasps[:, 3:7]))
    spread_err = np.degrees(np.abs(decoded[:, 7] - primitives.grasps[:, 7]))
    kl = kl_per_latent(mean, logvar).double().mean(dim=0).numpy()
    return {
        "pos_err_m": float(pos_err.mean()),
        "ori_err_deg": float(ori_err.mean()),
        "spread_err_deg": float(spread_err.mean()),
        "used_latents": int((kl > USED_LATENT_KL_NATS).sum()),
        "kl": float(kl.sum()),
        "kl_per_latent": [round(float(v), 4) for v in kl],
    }


def train(
    primitives: PrimitiveSet,
    config: TrainConfig | None = None,
    *,
    progress: bool = False,
    checkpoint_path: Path | None = None,
    verified: VerifiedGrasps | None = None,
    on_epoch: Callable[[int, int], None] | None = None,
) -> TrainResult:
    """Train one HGG on `primitives` (and `verified` grasps beside them: `training.verified`);
    returns the best (held-out) model and its metrics, measured on the primitives.
    `on_epoch(done, max_epochs)` is called after each epoch (the trainer's job progress)."""
    config = check_train_config(config or default_train_config())
    started = time.perf_counter()
    threads, deterministic = torch.get_num_threads(), torch.are_deterministic_algorithms_enabled()
    torch.set_num_threads(config.threads)
    torch.use_deterministic_algorithms(True)
    try:
        return _train(primitives, config, progress, checkpoint_path, started, verified, on_epoch)
    finally:
        torch.set_num_threads(threads)
        torch.use_deterministic_algorithms(deterministic)


def _train(
    primitives: PrimitiveSet,
    config: TrainConfig,
    progress: bool,
    checkpoint_path: Path | None,
    started: float,
    verified: VerifiedGrasps | None,
    on_epoch: Callable[[int, int], None] | None = None,
) -> TrainResult:
    train_idx, val_idx = split_indices(primitives, config.val_fraction, config.seed)
    train_set, val_set = primitives.subset(train_idx), primitives.subset(val_idx)
    rows = training_rows(train_set, verified)
    normalizer = Normalizer.fit(rows)
    x_train, p_train = _tensors(rows, normalizer)
    x_val, p_val = _tensors(val_set, normalizer)
    has_val = len(val_set) > 0

    torch.manual_seed(config.seed)
    generator = torch.Generator().manual_seed(config.seed)
    model_args = args_for_param_count(config.target_params, config.latent_size)
    model = HGG(model_args)
    # foreach: one fused update for all tensors, about 15 % less time per step on CPU.
    optimizer = torch.optim.Adam(model.parameters(), lr=config.learning_rate, foreach=True)
    n = x_train.shape[0]
    n_batches = min(math.ceil(n / config.batch_size), config.max_steps_per_epoch)
    logger.info(
        "training HGG: %d train / %d held-out primitives%s, %d parameters, n=%d, beta=%g",
        len(train_set),
        len(val_set),
        f" and {len(verified)} verified grasps" if verified is not None else "",
        param_count(model),
        config.latent_size,
        config.beta,
    )

    best_loss = math.inf
    best_state: dict[str, Any] = {}
    best_epoch = 0
    step = 0
    history: list[dict[str, float]] = []
    epoch = 0
    val_loss = math.nan
    bar = tqdm(range(config.max_epochs), desc="train", unit="epoch", disable=not progress)
    for epoch in bar:
        lr = learning_rate(epoch, config)
        for group in optimizer.param_groups:
            group["lr"] = lr
        model.train()
        order = torch.randperm(n, generator=generator)
        # Near-equal batches of at most batch_size: every row trains each epoch and no
        # batch is a ragged remainder of a few rows.
        for batch in torch.tensor_split(order, n_batches):
            x, p = x_train[batch], p_train[batch]
            noise = torch.randn(x.shape[0], model_args.latent_size, generator=generator)
            pred, mean, logvar = model(x, p, noise)
            loss, _, _ = hgg_loss(pred, x, mean, logvar, config.beta)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), config.grad_clip)
            optimizer.step()
            step += 1
        if on_epoch is not None:
            on_epoch(epoch + 1, config.max_epochs)

        if (epoch + 1) % config.eval_interval == 0 or epoch + 1 == config.max_epochs:
            train_loss = evaluate_loss(model, x_train, p_train, config.beta)
            val_loss = evaluate_loss(model, x_val, p_val, config.beta) if has_val else train_loss
            history.append({"epoch": epoch + 1, "lr": lr, "train": train_loss, "val": val_loss})
            if val_loss < best_loss:
                best_loss, best_epoch = val_loss, epoch + 1
                best_state = {
                    "model": copy.deepcopy(model.state_dict()),
                    "optimizer": copy.deepcopy(optimizer.state_dict()),
                    "epoch": epoch + 1,
                    "step": step,
                }
            # Without held-out rows the checkpoint is chosen on the training loss: no "val".
            shown: dict[str, object] = {"train": f"{train_loss:.4g}"}
            if has_val:
                shown["val"] = f"{val_loss:.4g}"
            bar.set_postfix(ordered_dict={**shown, "best": best_epoch})
            if (epoch + 1) % config.log_interval == 0:
                logger.info(
                    "epoch %d lr %.2e train %.5f%s best %.5f@%d",
                    epoch + 1,
                    lr,
                    train_loss,
                    f" val {val_loss:.5f}" if has_val else "",
                    best_loss,
                    best_epoch,
                )
            if epoch + 1 - best_epoch >= config.patience:
                logger.info("early stop at epoch %d (best %d)", epoch + 1, best_epoch)
                break
    bar.close()
    if not best_state:
        raise TrainingError(
            f"training diverged: the loss is not finite (last held-out loss {val_loss})"
        )

    model.load_state_dict(best_state["model"])
    metrics = reconstruction_metrics(model, normalizer, train_set)
    if has_val:
        val_metrics = reconstruction_metrics(model, normalizer, val_set)
        metrics["val_pos_err_m"] = val_metrics["pos_err_m"]
        metrics["val_ori_err_deg"] = val_metrics["ori_err_deg"]
    checkpoint: dict[str, Any] = {
        "model": best_state["model"],
        "optimizer": best_state["optimizer"],
        "model_args": asdict(model_args),
        "normalizer": normalizer.to_json(),
        "step": best_state["step"],
        "epoch": best_state["epoch"],
        "best_val_loss": best_loss,
        "config": asdict(config),
        "primitives_sha256": primitives.sha256,
        "verified": None if verified is None else verified.record(),
    }
    if checkpoint_path is not None:
        save_checkpoint(checkpoint, checkpoint_path)
    elapsed = time.perf_counter() - started
    logger.info("trained in %.1f s, %d epochs, best at %d", elapsed, epoch + 1, best_epoch)
    return TrainResult(
        model=model,
        model_args=model_args,
        normalizer=normalizer,
        config=config,
        metrics=metrics,
        checkpoint=checkpoint,
        epochs=epoch + 1,
        train_seconds=elapsed,
        primitives_sha256=primitives.sha256,
        n_train=len(train_set),
        n_val=len(val_set),
        history=history,
        verified=verified,
    )


def save_checkpoint(checkpoint: dict[str, Any], path: Path) -> None:
    """Write atomically: a temporary file in the same directory, then a rename."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    try:
        torch.save(checkpoint, tmp)
        tmp.replace(path)
    finally:
        tmp.unlink(missing_ok=True)


def load_checkpoint(path: Path) -> tuple[HGG, Normalizer, dict[str, Any]]:
    """Rebuild the model and normaliser from a checkpoint written by `save_checkpoint`."""
    checkpoint = torch.load(path, map_location="cpu", weights_only=True)
    model = HGG(HGGArgs(**checkpoint["model_args"]))
    model.load_state_dict(checkpoint["model"])
    model.eval()
    return model, Normalizer.from_json(checkpoint["normalizer"]), checkpoint
