"""Primitive grasp datasets for training: loading with the training minimum, the canonical hash,
normalisation, splits.

A primitives CSV (design.md section 7) has the header
`x,y,z,qx,qy,qz,qw,theta,a,b,c,d,stable_pose,grasp_type`, one primitive grasp a row. Reading,
validation and writing live in `grasp.primitives` (shared with the asset generator, seeding
and the service); this module re-exports them under the names training has always used and
adds what only training needs: at least `MIN_PRIMITIVES` rows, the `Normalizer` and the
stratified split.

Validation collects every problem and raises one `DatasetError` whose message names the CSV
line numbers (the header is line 1), so an operator can fix the file in one pass.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from grasp import primitives as _primitives
from grasp import quaternion as quat
from grasp.gripper import SPREAD_RANGE_RAD
from grasp.objects import ObjectModel
from grasp.primitives import (
    MAX_LISTED_PROBLEMS,
    PRIMITIVE_COLUMNS,
    QW_ZERO_TOLERANCE,
    PrimitiveSet,
    canonical_quaternions,
    write_primitives,
)
from grasp.primitives import PrimitivesError as DatasetError

__all__ = [
    "MAX_LISTED_PROBLEMS",
    "MIN_PRIMITIVES",
    "PRIMITIVE_COLUMNS",
    "QW_ZERO_TOLERANCE",
    "DatasetError",
    "Normalizer",
    "PrimitiveSet",
    "canonical_quaternions",
    "load_primitives",
    "primitives_from_arrays",
    "split_indices",
    "write_primitives",
]

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

MIN_PRIMITIVES = _primitives.MIN_TRAINING_PRIMITIVES
"""Fewer primitives than this cannot train a VAE worth serving (the paper uses 118-145)."""

POSITION_MARGIN_FRACTION = 0.1
"""Positions are mapped to (0, 1) for the decoder's sigmoid with this share of their range
added on each side, so that no training target sits near an asymptote."""

MIN_POSITION_SPAN_M = 0.01
"""An axis on which every primitive has (nearly) the same coordinate still gets a 1 cm range."""

PLANE_STD_FLOOR = 0.05
"""Floor on the standard deviation of each plane component (normal components and d in m).
Objects have 2-3 stable poses, so a component can be constant over the data set; the floor
keeps a new, slightly different table plane from being blown up at inference."""


def load_primitives(path: str | Path, obj: ObjectModel | None = None) -> PrimitiveSet:
    """Read and validate a primitives CSV with at least `MIN_PRIMITIVES` rows; with `obj`,
    every row's stable pose and table plane must be one of `obj`'s (another object's file
    is refused). `DatasetError` names the bad lines."""
    return _primitives.read_primitives(path, min_rows=MIN_PRIMITIVES, obj=obj)


def primitives_from_arrays(
    grasps_with_planes: ArrayLike,
    stable_poses: Sequence[int] | ArrayLike,
    grasp_types: Sequence[str],
    *,
    source: str = "<arrays>",
    line_numbers: Sequence[int] | None = None,
) -> PrimitiveSet:
    """Validate `(N, 12)` primitives (grasp then plane), at least `MIN_PRIMITIVES`, and return
    them canonical. Problems name `line_numbers[i]` when given, else the 0-based row index."""
    return _primitives.primitives_from_arrays(
        grasps_with_planes,
        stable_poses,
        grasp_types,
        source=source,
        line_numbers=line_numbers,
        min_rows=MIN_PRIMITIVES,
    )


@dataclass(frozen=True)
class Normalizer:
    """Maps physical primitives to the network's units and back; fit on the training set and
    stored with the model (checkpoint, ONNX graph constants, model card).

    Positions: `(p - low) / (high - low)` lands the training data in about [0.08, 0.92].
    Quaternions: unchanged (already unit). Spread: `theta / (pi/2)` in [0, 1].
    Planes: standardised per component with a floor on the standard deviation.
    """

    position_low: tuple[float, float, float]
    position_high: tuple[float, float, float]
    plane_mean: tuple[float, float, float, float]
    plane_std: tuple[float, float, float, float]
    spread_scale: float = field(default=SPREAD_RANGE_RAD[1])

    @classmethod
    def fit(cls, primitives: PrimitiveSet) -> Normalizer:
        pos = primitives.grasps[:, :3]
        lo, hi = pos.min(axis=0), pos.max(axis=0)
        centre = 0.5 * (lo + hi)
        span = np.maximum(hi - lo, MIN_POSITION_SPAN_M)
        lo = centre - span * (0.5 + POSITION_MARGIN_FRACTION)
        hi = centre + span * (0.5 + POSITION_MARGIN_FRACTION)
        mean = primitives.planes.mean(axis=0)
        std = np.maximum(primitives.planes.std(axis=0), PLANE_STD_FLOOR)
        return cls(
            position_low=(float(lo[0]), float(lo[1]), float(lo[2])),
            position_high=(float(hi[0]), float(hi[1]), float(hi[2])),
            plane_mean=(float(mean[0]), float(mean[1]), float(mean[2]), float(mean[3])),
            plane_std=(float(std[0]), float(std[1]), float(std[2]), float(std[3])),
        )

    @property
    def position_span(self) -> FloatArray:
        return np.asarray(self.position_high) - np.asarray(self.position_low)

    def grasps_to_model(self, grasps: ArrayLike) -> FloatArray:
        g = np.array(grasps, dtype=np.float64)
        g[:, :3] = (g[:, :3] - np.asarray(self.position_low)) / self.position_span
        g[:, 7] = g[:, 7] / self.spread_scale
        return g

    def grasps_from_model(self, values: ArrayLike) -> FloatArray:
        g = np.array(values, dtype=np.float64)
        g[:, :3] = np.asarray(self.position_low) + g[:, :3] * self.position_span
        g[:, 3:7] = quat.canonical(quat.normalize(g[:, 3:7]))
        g[:, 7] = np.clip(g[:, 7] * self.spread_scale, *SPREAD_RANGE_RAD)
        return g

    def planes_to_model(self, planes: ArrayLike) -> FloatArray:
        p = np.asarray(planes, dtype=np.float64)
        return (p - np.asarray(self.plane_mean)) / np.asarray(self.plane_std)

    def to_json(self) -> dict[str, Any]:
        return {
            "position_low": list(self.position_low),
            "position_high": list(self.position_high),
            "plane_mean": list(self.plane_mean),
            "plane_std": list(self.plane_std),
            "spread_scale": self.spread_scale,
        }

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> Normalizer:
        lo = [float(v) for v in data["position_low"]]
        hi = [float(v) for v in data["position_high"]]
        mean = [float(v) for v in data["plane_mean"]]
        std = [float(v) for v in data["plane_std"]]
        return cls(
            position_low=(lo[0], lo[1], lo[2]),
            position_high=(hi[0], hi[1], hi[2]),
            plane_mean=(mean[0], mean[1], mean[2], mean[3]),
            plane_std=(std[0], std[1], std[2], std[3]),
            spread_scale=float(data.get("spread_scale", math.pi / 2)),
        )


def split_indices(
    primitives: PrimitiveSet, val_fraction: float, seed: int
) -> tuple[IntArray, IntArray]:
    """Train and held-out row indices, stratified by (stable pose, grasp type).

    Each group gives `floor(val_fraction * size)` rows to the held-out split, so a group of
    one or a few variants stays whole in training: the model must see every grasp type.
    """
    if not 0.0 <= val_fraction < 1.0:
        raise ValueError("val_fraction must be in [0, 1)")
    rng = np.random.default_rng(seed)
    train: list[int] = []
    val: list[int] = []
    groups = primitives.groups()
    for key in sorted(groups):
        members = np.asarray(groups[key])
        members = members[rng.permutation(members.size)]
        k = int(math.floor(val_fraction * members.size))
        val.extend(members[:k].tolist())
        train.extend(members[k:].tolist())
    return np.sort(np.asarray(train, dtype=np.int64)), np.sort(np.asarray(val, dtype=np.int64))
