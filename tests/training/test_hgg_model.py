"""The HGG network, its loss and the serving decoder."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from training.dataset import Normalizer, canonical_quaternions
from training.model import (
    HGG,
    HGGArgs,
    PhysicalDecoder,
    _count,
    args_for_param_count,
    hgg_loss,
    kl_per_latent,
    param_count,
)


@pytest.mark.parametrize("target", [12_000, 30_000])
@pytest.mark.parametrize("latent", [2, 3, 6])
def test_width_follows_the_parameter_budget(target: int, latent: int) -> None:
    args = args_for_param_count(target, latent)
    model = HGG(args)
    assert param_count(model) == _count(args)
    assert abs(param_count(model) - target) / target < 0.03
    assert args.latent_size == latent
    assert args_for_param_count(2 * target, latent).hidden_width > args.hidden_width


def test_encoder_and_decoder_shapes_and_ranges() -> None:
    torch.manual_seed(0)
    model = HGG(HGGArgs(latent_size=4, hidden_width=24, group_width=12))
    x, p = torch.rand(16, 8), torch.randn(16, 4)
    mean, logvar = model.encode(x, p)
    assert mean.shape == logvar.shape == (16, 4)
    y = model.decode(3.0 * torch.randn(16, 4), p)
    assert y.shape == (16, 8)
    assert torch.allclose(y[:, 3:7].norm(dim=1), torch.ones(16), atol=1e-6)
    assert ((y[:, :3] > 0) & (y[:, :3] < 1)).all() and ((y[:, 7] > 0) & (y[:, 7] < 1)).all()
    # The decoder really is conditioned on the table plane.
    z = torch.zeros(16, 4)
    assert not torch.allclose(model.decode(z, p), model.decode(z, -p))


def _random_batch(n: int = 32) -> tuple[torch.Tensor, ...]:
    gen = torch.Generator().manual_seed(1)
    pred = torch.rand(n, 8, generator=gen)
    pred[:, 3:7] = torch.nn.functional.normalize(torch.randn(n, 4, generator=gen), dim=1)
    target = torch.rand(n, 8, generator=gen)
    target[:, 3:7] = torch.nn.functional.normalize(torch.randn(n, 4, generator=gen), dim=1)
    mean, logvar = torch.randn(n, 3, generator=gen), torch.randn(n, 3, generator=gen)
    return pred, target, mean, logvar


def test_loss_does_not_care_which_sign_a_quaternion_has() -> None:
    pred, target, mean, logvar = _random_batch()
    flip = torch.ones(32, 1)
    flip[::2] = -1.0
    target_flipped = target.clone()
    target_flipped[:, 3:7] *= flip
    pred_flipped = pred.clone()
    pred_flipped[:, 3:7] *= -flip
    base, rec, _ = hgg_loss(pred, target, mean, logvar, 5e-4)
    assert torch.allclose(hgg_loss(pred, target_flipped, mean, logvar, 5e-4)[0], base)
    assert torch.allclose(hgg_loss(pred_flipped, target, mean, logvar, 5e-4)[0], base)
    # A plain MSE would have changed: the test sees the difference.
    naive = (pred - target).square().mean(0).sum()
    naive_flipped = (pred - target_flipped).square().mean(0).sum()
    assert not torch.allclose(naive, naive_flipped)
    assert rec <= naive + 1e-6


def test_loss_is_the_sum_of_per_parameter_mses_plus_beta_kl() -> None:
    pred, target, mean, logvar = _random_batch()
    target[:, 3:7] = pred[:, 3:7]  # orientation exact: only position and spread contribute
    total, rec, kl = hgg_loss(pred, target, mean, logvar, beta=0.5)
    expected_rec = sum(((pred[:, j] - target[:, j]) ** 2).mean() for j in (0, 1, 2, 7))
    assert torch.isclose(rec, torch.as_tensor(expected_rec))
    assert torch.isclose(total, rec + 0.5 * kl)
    assert torch.isclose(kl, kl_per_latent(mean, logvar).sum(1).mean())
    zero = torch.zeros(4, 3)
    assert torch.count_nonzero(kl_per_latent(zero, zero)) == 0


def test_serving_decoder_matches_the_model_between_normalisers() -> None:
    torch.manual_seed(0)
    model = HGG(args_for_param_count(5_000, 3)).eval()
    normalizer = Normalizer(
        position_low=(-0.1, -0.12, -0.02),
        position_high=(0.1, 0.08, 0.2),
        plane_mean=(0.1, -0.2, 0.3, 0.04),
        plane_std=(0.5, 0.05, 0.7, 0.05),
    )
    decoder = PhysicalDecoder(model, normalizer).eval()
    rng = np.random.default_rng(0)
    z = rng.standard_normal((64, 3))
    normals = rng.standard_normal((64, 3))
    planes = np.column_stack(
        [normals / np.linalg.norm(normals, axis=1, keepdims=True), rng.uniform(0, 0.1, 64)]
    )
    with torch.no_grad():
        got = (
            decoder(
                torch.tensor(z, dtype=torch.float32),
                torch.tensor(3.0 * planes, dtype=torch.float32),
            )
            .double()
            .numpy()
        )
        y = model.decode(
            torch.tensor(z, dtype=torch.float32),
            torch.tensor(normalizer.planes_to_model(planes), dtype=torch.float32),
        )
    expected = normalizer.grasps_from_model(y.double().numpy())
    expected[:, 3:7] = canonical_quaternions(expected[:, 3:7])
    assert np.abs(got - expected).max() < 1e-5
    assert np.all(got[:, 6] >= 0.0)
    assert np.all((got[:, 7] >= 0.0) & (got[:, 7] <= np.pi / 2))
