"""Primitive grasp datasets: loading, validation, the canonical hash, normalisation, splits.

A primitives CSV (design.md section 7) has the header
`x,y,z,qx,qy,qz,qw,theta,a,b,c,d,stable_pose,grasp_type`, one primitive grasp a row: the
eight grasp parameters, the table plane of the stable pose it was made for, the stable pose's
index and a free-form grasp-type label. Everything is in the object frame F_obj.

Validation collects every problem and raises one `DatasetError` whose message names the CSV
line numbers (the header is line 1), so an operator can fix the file in one pass.
"""

from __future__ import annotations

import csv
import hashlib
import math
from collections import defaultdict
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from grasp import quaternion as quat
from grasp.gripper import SPREAD_RANGE_RAD
from grasp.plane import planes_close
from grasp.vector import (
    GRASP_WITH_PLANE_COLUMNS,
    POSITION_LIMIT_M,
    SPREAD_TOLERANCE_RAD,
)

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

PRIMITIVE_COLUMNS = (*GRASP_WITH_PLANE_COLUMNS, "stable_pose", "grasp_type")
"""The CSV header, in this order (design.md section 7)."""

MIN_PRIMITIVES = 20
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

MAX_LISTED_PROBLEMS = 8
"""A message lists this many problems and counts the rest."""


class DatasetError(ValueError):
    """A primitive data set that cannot be used; `lines` are the offending CSV line numbers
    (or 0-based row indices for in-memory arrays)."""

    def __init__(self, message: str, lines: Sequence[int] = ()) -> None:
        super().__init__(message)
        self.lines = tuple(lines)


@dataclass(frozen=True, eq=False)
class PrimitiveSet:
    """Validated primitives: canonical grasps (unit quaternion, `qw >= 0`), unit-normal planes."""

    grasps: FloatArray
    """(N, 8) `x y z qx qy qz qw theta`."""
    planes: FloatArray
    """(N, 4) `a b c d` of each primitive's table plane."""
    stable_poses: IntArray
    grasp_types: tuple[str, ...]
    source: str = "<arrays>"

    def __len__(self) -> int:
        return int(self.grasps.shape[0])

    @property
    def sha256(self) -> str:
        """Hash of the canonical data, independent of CSV formatting and row order."""
        rows = sorted(
            ",".join(f"{round(float(v), 9) + 0.0:.9f}" for v in (*g, *p)) + f",{s},{t}"
            for g, p, s, t in zip(
                self.grasps, self.planes, self.stable_poses, self.grasp_types, strict=True
            )
        )
        return hashlib.sha256("\n".join(rows).encode()).hexdigest()

    def subset(self, indices: ArrayLike) -> PrimitiveSet:
        idx = np.asarray(indices, dtype=np.int64)
        return PrimitiveSet(
            grasps=self.grasps[idx],
            planes=self.planes[idx],
            stable_poses=self.stable_poses[idx],
            grasp_types=tuple(self.grasp_types[i] for i in idx),
            source=self.source,
        )

    def groups(self) -> dict[tuple[int, str], list[int]]:
        """Row indices of each (stable pose, grasp type) group, in row order."""
        out: dict[tuple[int, str], list[int]] = defaultdict(list)
        for i, key in enumerate(zip(self.stable_poses.tolist(), self.grasp_types, strict=True)):
            out[key].append(i)
        return dict(out)


QW_ZERO_TOLERANCE = 1e-9


def canonical_quaternions(q: FloatArray) -> FloatArray:
    """One representative per rotation: `qw > 0`, or, for half-turns (`qw` = 0 within
    `QW_ZERO_TOLERANCE`, common in hand-made primitives such as a top-down grasp), the first
    non-zero vector component positive. `grasp.quaternion.canonical` leaves that tie open, and
    the data hash must not depend on how a file wrote the sign of a half-turn."""
    out = quat.canonical(q)
    tie = np.abs(out[:, 3]) <= QW_ZERO_TOLERANCE
    if tie.any():
        vec = out[tie, :3]
        first = np.argmax(np.abs(vec) > QW_ZERO_TOLERANCE, axis=1)
        sign = np.where(vec[np.arange(vec.shape[0]), first] < 0.0, -1.0, 1.0)
        out[tie] *= sign[:, None]
        out[tie, 3] = np.abs(out[tie, 3])
    return out


def _describe(problems: list[tuple[int, str]], where: str, source: str) -> DatasetError:
    problems.sort()
    shown = "; ".join(f"{where} {line}: {text}" for line, text in problems[:MAX_LISTED_PROBLEMS])
    more = len(problems) - MAX_LISTED_PROBLEMS
    suffix = f"; and {more} more" if more > 0 else ""
    count = len({line for line, _ in problems})
    noun = "row" if count == 1 else "rows"
    return DatasetError(
        f"{source}: {count} bad {noun}: {shown}{suffix}", sorted({ln for ln, _ in problems})
    )


def load_primitives(path: str | Path) -> PrimitiveSet:
    """Read and validate a primitives CSV; `DatasetError` names the bad lines."""
    path = Path(path)
    source = path.name
    try:
        handle = path.open(newline="", encoding="utf-8")
    except OSError as exc:
        raise DatasetError(f"{path}: cannot read primitives ({exc.strerror})") from None
    values: list[list[float]] = []
    stable: list[int] = []
    types: list[str] = []
    lines: list[int] = []
    problems: list[tuple[int, str]] = []
    with handle:
        reader = csv.reader(handle)
        header = next(reader, None)
        if header is None:
            raise DatasetError(
                f"{source}: empty file, expected the header {','.join(PRIMITIVE_COLUMNS)}"
            )
        if tuple(h.strip() for h in header) != PRIMITIVE_COLUMNS:
            raise DatasetError(
                f"{source}: line 1: header must be {','.join(PRIMITIVE_COLUMNS)}", [1]
            )
        for row in reader:
            line = reader.line_num
            if not row or all(not cell.strip() for cell in row):
                continue
            if len(row) != len(PRIMITIVE_COLUMNS):
                problems.append((line, f"{len(row)} fields, expected {len(PRIMITIVE_COLUMNS)}"))
                continue
            numbers: list[float] = []
            for name, cell in zip(GRASP_WITH_PLANE_COLUMNS, row, strict=False):
                try:
                    numbers.append(float(cell))
                except ValueError:
                    problems.append((line, f"{name} is not a number ({cell.strip()!r})"))
                    break
            else:
                try:
                    pose = int(row[12])
                except ValueError:
                    problems.append((line, f"stable_pose is not an integer ({row[12].strip()!r})"))
                    continue
                values.append(numbers)
                stable.append(pose)
                types.append(row[13].strip())
                lines.append(line)
    if problems:
        raise _describe(problems, "line", source)
    return primitives_from_arrays(
        np.asarray(values, dtype=np.float64).reshape(-1, 12),
        stable,
        types,
        source=source,
        line_numbers=lines,
    )


def primitives_from_arrays(
    grasps_with_planes: ArrayLike,
    stable_poses: Sequence[int] | ArrayLike,
    grasp_types: Sequence[str],
    *,
    source: str = "<arrays>",
    line_numbers: Sequence[int] | None = None,
) -> PrimitiveSet:
    """Validate `(N, 12)` primitives (grasp then plane) and return them canonical.

    Problems name `line_numbers[i]` when given (CSV lines), else the 0-based row index.
    """
    arr = np.array(grasps_with_planes, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != 12:
        raise DatasetError(f"{source}: primitives must be (N, 12), got shape {arr.shape}")
    poses = np.asarray(stable_poses, dtype=np.int64).reshape(-1)
    if poses.shape[0] != arr.shape[0] or len(grasp_types) != arr.shape[0]:
        raise DatasetError(f"{source}: stable_pose and grasp_type need one value per primitive")
    where = "line" if line_numbers is not None else "row"
    label = list(line_numbers) if line_numbers is not None else list(range(arr.shape[0]))
    problems: list[tuple[int, str]] = []

    finite = np.isfinite(arr)
    for i in np.flatnonzero(~finite.all(axis=1)):
        names = ", ".join(GRASP_WITH_PLANE_COLUMNS[j] for j in np.flatnonzero(~finite[i]))
        problems.append((label[i], f"{names} not finite"))
    ok = finite.all(axis=1)

    far = ok & (np.abs(arr[:, :3]) > POSITION_LIMIT_M).any(axis=1)
    for i in np.flatnonzero(far):
        problems.append((label[i], f"position beyond {POSITION_LIMIT_M} m of the object frame"))

    q_norm = np.linalg.norm(arr[:, 3:7], axis=1)
    for i in np.flatnonzero(ok & (np.abs(q_norm - 1.0) > quat.UNIT_TOLERANCE)):
        problems.append(
            (
                label[i],
                f"quaternion not unit (norm {q_norm[i]:.4f}, tolerance {quat.UNIT_TOLERANCE})",
            )
        )

    low, high = SPREAD_RANGE_RAD
    theta = arr[:, 7]
    bad_theta = ok & ((theta < low - SPREAD_TOLERANCE_RAD) | (theta > high + SPREAD_TOLERANCE_RAD))
    for i in np.flatnonzero(bad_theta):
        problems.append((label[i], f"theta {theta[i]:.4f} rad outside [0, pi/2]"))

    n_norm = np.linalg.norm(arr[:, 8:11], axis=1)
    for i in np.flatnonzero(ok & (n_norm < 1e-9)):
        problems.append((label[i], "table plane normal (a, b, c) is zero"))
    # Plane normals off unit by more than the tolerance are rescaled (design.md section 3).
    plane_ok = ok & (n_norm >= 1e-9)
    planes = np.where(
        plane_ok[:, None], arr[:, 8:12] / np.where(n_norm > 0, n_norm, 1.0)[:, None], 0
    )

    for i in np.flatnonzero(poses < 0):
        problems.append((label[i], f"stable_pose {poses[i]} is negative"))

    # Every primitive of one stable pose must sit on the same table.
    first_of_pose: dict[int, int] = {}
    for i in np.flatnonzero(plane_ok):
        pose = int(poses[i])
        ref = first_of_pose.setdefault(pose, int(i))
        if ref != i and not planes_close(planes[ref], planes[i]):
            problems.append(
                (
                    label[i],
                    f"table plane differs from stable pose {pose}'s plane on {where} {label[ref]}",
                )
            )

    if problems:
        raise _describe(problems, where, source)
    if arr.shape[0] < MIN_PRIMITIVES:
        span = f"{where}s {label[0]}-{label[-1]}" if label else "no rows"
        raise DatasetError(
            f"{source}: {arr.shape[0]} primitives ({span}); at least {MIN_PRIMITIVES} are needed",
            label,
        )
    grasps = arr[:, :8].copy()
    grasps[:, 3:7] = canonical_quaternions(grasps[:, 3:7] / q_norm[:, None])
    grasps[:, 7] = np.clip(theta, low, high)
    return PrimitiveSet(
        grasps=grasps,
        planes=planes,
        stable_poses=poses,
        grasp_types=tuple(str(t) for t in grasp_types),
        source=source,
    )


def write_primitives(path: str | Path, primitives: PrimitiveSet) -> None:
    """Write primitives as a CSV with the design.md header (full float precision)."""
    with Path(path).open("w", newline="", encoding="utf-8") as handle:
        writer = csv.writer(handle)
        writer.writerow(PRIMITIVE_COLUMNS)
        for g, p, s, t in zip(
            primitives.grasps,
            primitives.planes,
            primitives.stable_poses,
            primitives.grasp_types,
            strict=True,
        ):
            writer.writerow([*(repr(float(v)) for v in (*g, *p)), int(s), t])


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
