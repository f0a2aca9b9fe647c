"""The training loop: reproducibility, early stopping, checkpoints, metrics, quality."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from training.dataset import load_primitives
from training.train import (
    TrainConfig,
    default_train_config,
    learning_rate,
    load_checkpoint,
    reconstruction_metrics,
    train,
)


def test_learning_rate_warms_up_then_decays_to_the_floor() -> None:
    config = replace(default_train_config(), max_epochs=1000, warmup_epochs=10)
    rates = [learning_rate(e, config) for e in range(1000)]
    assert rates[0] < rates[5] < rates[9] == pytest.approx(config.learning_rate)
    assert all(a >= b for a, b in zip(rates[10:], rates[11:], strict=False))
    assert rates[-1] == pytest.approx(config.min_learning_rate, rel=1e-3)
    assert learning_rate(5000, config) == pytest.approx(config.min_learning_rate)


def test_same_seed_same_weights_other_seed_other_weights(
    primitives_csv: Path, config_factory: Callable[..., TrainConfig]
) -> None:
    prims = load_primitives(primitives_csv)
    a = train(prims, config_factory(max_epochs=15))
    b = train(prims, config_factory(max_epochs=15))
    c = train(prims, config_factory(max_epochs=15, seed=1))
    for key, value in a.model.state_dict().items():
        assert torch.equal(value, b.model.state_dict()[key]), key
    assert any(not torch.equal(v, c.model.state_dict()[k]) for k, v in a.model.state_dict().items())
    assert a.metrics == b.metrics


def test_metrics_checkpoint_and_early_stop(
    tmp_path: Path, primitives_csv: Path, config_factory: Callable[..., TrainConfig]
) -> None:
    prims = load_primitives(primitives_csv)
    ckpt = tmp_path / "run" / "hgg.pt"
    config = config_factory(max_epochs=400, patience=10, val_fraction=0.15)
    result = train(prims, config, checkpoint_path=ckpt)
    assert result.epochs < 400  # stopped early: the held-out loss stopped improving
    m = result.metrics
    for name in ("pos_err_m", "ori_err_deg", "used_latents", "kl", "val_pos_err_m"):
        assert np.isfinite(m[name]), name
    assert 0 <= m["used_latents"] <= 3
    assert result.n_train + result.n_val == len(prims) and result.n_val > 0
    assert set(result.checkpoint) >= {
        "model",
        "optimizer",
        "model_args",
        "step",
        "best_val_loss",
        "config",
        "normalizer",
    }
    model, normalizer, saved = load_checkpoint(ckpt)
    assert saved["epoch"] == result.checkpoint["epoch"]
    again = reconstruction_metrics(model, normalizer, prims.subset(range(len(prims))))
    direct = reconstruction_metrics(result.model, result.normalizer, prims)
    assert again["pos_err_m"] == pytest.approx(direct["pos_err_m"])
    assert not list(ckpt.parent.glob(".*tmp"))


def test_reconstructs_an_easy_set_within_millimetres(
    tmp_path: Path,
    rows_factory: Callable[..., list[list[object]]],
    csv_writer: Callable[[Path, list[list[object]]], Path],
) -> None:
    """Two stable poses, 80 primitives on circles: the default network, trained properly,
    must reconstruct positions to a few millimetres and orientations to a few degrees (the
    paper reports 4-9 mm and 1-2 deg on real primitives)."""
    two_poses = ((0.0, 0.0, 1.0, 0.05), (1.0, 0.0, 0.0, 0.04))
    csv_path = csv_writer(tmp_path / "easy.csv", rows_factory(80, 3, two_poses))
    prims = load_primitives(csv_path)
    result = train(prims, replace(default_train_config(), max_epochs=1500))
    assert result.metrics["pos_err_m"] < 0.005
    assert result.metrics["ori_err_deg"] < 5.0
    assert result.metrics["used_latents"] >= 1
    assert result.train_seconds < 60.0


def test_without_a_held_out_split_every_primitive_trains_and_the_training_loss_selects(
    primitives_csv: Path, config_factory: Callable[..., TrainConfig]
) -> None:
    prims = load_primitives(primitives_csv)
    config = config_factory(max_epochs=60, val_fraction=0.0)
    result = train(prims, config)
    assert result.n_train == len(prims) and result.n_val == 0
    assert "val_pos_err_m" not in result.metrics
    train_losses = [h["train"] for h in result.history]
    assert result.checkpoint["best_val_loss"] == min(train_losses)
    best = train_losses.index(min(train_losses))
    assert result.checkpoint["epoch"] == result.history[best]["epoch"]
