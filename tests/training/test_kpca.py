"""Kernel-PCA grasp-space dimension on data whose dimension is known."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from training.dataset import load_primitives
from training.kpca import grasp_space_dimension, primitives_dimension


def _curved_manifold(dimension: int, n: int = 150, ambient: int = 8, seed: int = 0) -> np.ndarray:
    """`n` points on a smooth, curved `dimension`-D manifold in `ambient`-D, unit-ish range."""
    rng = np.random.default_rng(seed)
    t = rng.uniform(-1.0, 1.0, (n, dimension))
    mix = rng.standard_normal((dimension, ambient))
    return 0.5 + 0.4 * np.tanh(t @ mix)


@pytest.mark.parametrize("dimension", [1, 2, 3])
def test_low_dimensional_manifolds_come_out_at_their_dimension(dimension: int) -> None:
    result = grasp_space_dimension(_curved_manifold(dimension))
    assert result.dimension in (dimension, dimension + 1)
    assert result.gamma == pytest.approx(1 / 8)
    assert result.explained[result.dimension - 1] >= 0.9
    if result.dimension > 1:
        assert result.explained[result.dimension - 2] < 0.9


def test_more_dimensions_need_more_eigenvalues() -> None:
    two = grasp_space_dimension(_curved_manifold(2)).dimension
    six = grasp_space_dimension(_curved_manifold(6)).dimension
    assert six >= 5 > two


def test_primitives_dimension_is_between_one_and_eight(primitives_csv: Path) -> None:
    result = primitives_dimension(load_primitives(primitives_csv))
    assert 1 <= result.dimension <= 8
    assert result.n_samples == 150
    assert primitives_dimension(load_primitives(primitives_csv)) == result


def test_constant_data_is_refused() -> None:
    with pytest.raises(ValueError, match="do not vary"):
        grasp_space_dimension(np.ones((20, 8)))
