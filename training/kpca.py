"""The paper's grasp-space dimension: kernel-PCA on an object's primitives ("HGG Tuning",
subsection "Grasp Space Dimension & Latent Space Dimension").

scikit-learn's `KernelPCA` with an RBF kernel runs on the eight grasp parameters normalised
as the HGG sees them (`training.dataset.Normalizer`: positions to about [0.08, 0.92],
quaternion components as they are, spread / (pi/2)). The dimension is the number of
eigenvalues of the centred kernel matrix, largest first, needed to explain 90 % of their sum.

Gamma: `1 / n_features` = 1/8, scikit-learn's own default, which the paper, citing only
scikit-learn, most likely used. On data of about unit range it is a wide kernel (length scale
2, larger than the data's spread), close to linear PCA but allowing mild curvature: points on
a curved 2-D sheet in 8-D come out as 2, a 3-D one as 3. The median heuristic
(`1 / median squared distance`) is narrower and counts the curvature of a 2-D sheet as 5
dimensions, so it is not the default; `gamma` can be given.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from training.dataset import Normalizer, PrimitiveSet

VARIANCE_SHARE = 0.9
"""The paper's criterion: eigenvectors needed to retrieve 90 % of the information."""

PAPER_GRASP_SPACE_DIMENSION = {"pulley": 3, "bent_pipe": 4, "cinder_block": 4}
"""The paper's kernel-PCA results ("Grasp Space Dimension & Latent Space Dimension")."""


@dataclass(frozen=True)
class KpcaResult:
    dimension: int
    gamma: float
    variance_share: float
    n_samples: int
    explained: tuple[float, ...]
    """Cumulative share of the eigenvalue sum, for the first `dimension + 2` eigenvalues."""

    def to_json(self) -> dict[str, Any]:
        return {
            "dimension": self.dimension,
            "gamma": self.gamma,
            "variance_share": self.variance_share,
            "n_samples": self.n_samples,
            "cumulative_explained": [round(v, 6) for v in self.explained],
            "kernel": "rbf",
        }


def grasp_space_dimension(
    features: ArrayLike, variance_share: float = VARIANCE_SHARE, gamma: float | None = None
) -> KpcaResult:
    """Kernel-PCA dimension of `(N, D)` features (RBF kernel, `gamma` default `1 / D`)."""
    from sklearn.decomposition import KernelPCA  # local: scikit-learn is a heavy import

    x = np.asarray(features, dtype=np.float64)
    if x.ndim != 2 or x.shape[0] < 3:
        raise ValueError(f"kernel-PCA needs (N >= 3, D) features, got shape {x.shape}")
    if not 0.0 < variance_share <= 1.0:
        raise ValueError("variance_share must be in (0, 1]")
    g = float(gamma) if gamma is not None else 1.0 / x.shape[1]
    kpca = KernelPCA(kernel="rbf", gamma=g, eigen_solver="dense").fit(x)
    eigenvalues = np.clip(np.asarray(kpca.eigenvalues_, dtype=np.float64), 0.0, None)
    total = eigenvalues.sum()
    if total <= 0.0:
        raise ValueError("the features do not vary: every kernel eigenvalue is zero")
    cumulative = np.cumsum(eigenvalues) / total
    dimension = int(np.searchsorted(cumulative, variance_share - 1e-12) + 1)
    return KpcaResult(
        dimension=dimension,
        gamma=g,
        variance_share=variance_share,
        n_samples=int(x.shape[0]),
        explained=tuple(float(v) for v in cumulative[: dimension + 2]),
    )


def primitive_features(primitives: PrimitiveSet) -> np.ndarray:
    """The eight grasp parameters of each primitive in the HGG's normalised units."""
    return Normalizer.fit(primitives).grasps_to_model(primitives.grasps)


def primitives_dimension(
    primitives: PrimitiveSet, variance_share: float = VARIANCE_SHARE, gamma: float | None = None
) -> KpcaResult:
    return grasp_space_dimension(primitive_features(primitives), variance_share, gamma)
