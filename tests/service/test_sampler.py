"""The sampler's latents for unseeded requests: drawn in bulk, never handed out twice."""

from __future__ import annotations

import numpy as np

from service.sampler import LATENT_POOL_SIZE, _LatentPool


def test_unseeded_latents_are_fresh_slices_of_bulk_draws() -> None:
    pool = _LatentPool(np.random.default_rng(7))
    reference = np.random.default_rng(7)
    first = reference.standard_normal(LATENT_POOL_SIZE, dtype=np.float32)
    second = reference.standard_normal(LATENT_POOL_SIZE, dtype=np.float32)
    chunk = 48 * 3
    takes = [pool.take(48, 3) for _ in range(LATENT_POOL_SIZE // chunk)]
    assert all(t.shape == (48, 3) and t.dtype == np.float32 for t in takes)
    # In order, back to back, each value once ...
    np.testing.assert_array_equal(np.concatenate(takes).ravel(), first[: len(takes) * chunk])
    # ... and a take that does not fit in what is left starts a new draw (the tail unused).
    np.testing.assert_array_equal(pool.take(48, 3).ravel(), second[:chunk])
    big = pool.take(LATENT_POOL_SIZE, 2)  # more than a pool: drawn directly
    assert big.shape == (LATENT_POOL_SIZE, 2)
