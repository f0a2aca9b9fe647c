"""Synthetic primitive data sets for the training tests.

The bundled primitives are built elsewhere; these tests make their own: grasps around a
cylinder-like object (radius 4 cm, height 10 cm, centred on F_obj) resting in three stable
poses, with top and side grasp types laid on circles, at the four primitive spread values.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from grasp import quaternion as quat
from grasp.gripper import SPREAD_PRIMITIVE_VALUES_RAD
from training.dataset import PRIMITIVE_COLUMNS, load_primitives
from training.train import TrainConfig, TrainResult, default_train_config, train

OBJECT_HALF_HEIGHT_M = 0.05
OBJECT_RADIUS_M = 0.04

SYNTHETIC_PLANES = (
    (0.0, 0.0, 1.0, OBJECT_HALF_HEIGHT_M),  # standing on its base
    (1.0, 0.0, 0.0, OBJECT_RADIUS_M),  # lying on its side
    (0.0, 0.0, -1.0, OBJECT_HALF_HEIGHT_M),  # upside down
)


def _frame(normal: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors spanning the table's plane."""
    helper = np.array([0.0, 1.0, 0.0]) if abs(normal[1]) < 0.9 else np.array([1.0, 0.0, 0.0])
    u = np.cross(normal, helper)
    u /= np.linalg.norm(u)
    return u, np.cross(normal, u)


def _quaternion(approach: np.ndarray, x_axis: np.ndarray) -> np.ndarray:
    z = approach / np.linalg.norm(approach)
    x = x_axis - np.dot(x_axis, z) * z
    x /= np.linalg.norm(x)
    return quat.from_matrix(np.column_stack([x, np.cross(z, x), z]))


def synthetic_primitive_rows(
    n_rows: int = 150, seed: int = 0, planes: tuple[tuple[float, ...], ...] = SYNTHETIC_PLANES
) -> list[list[object]]:
    """`n_rows` primitives (CSV rows in design.md's column order), spread over the poses and
    grasp types: "top" grasps approach against the table normal from above the object, with
    the hand turned about the normal; "side" grasps approach horizontally from a circle around
    the object at mid height. Each type cycles through the four spread values."""
    rng = np.random.default_rng(seed)
    rows: list[list[object]] = []
    kinds = [(pose, kind) for pose in range(len(planes)) for kind in ("top", "side")]
    for i in range(n_rows):
        pose, kind = kinds[i % len(kinds)]
        plane = np.asarray(planes[pose], dtype=np.float64)
        normal = plane[:3]
        u, v = _frame(normal)
        phi = rng.uniform(0.0, 2.0 * math.pi) if kind == "side" else rng.uniform(0.0, math.pi)
        spread = SPREAD_PRIMITIVE_VALUES_RAD[(i // len(kinds)) % 4]
        if kind == "top":
            position = normal * 0.06 + 0.015 * rng.uniform(-1, 1) * u
            q = _quaternion(-normal, math.cos(phi) * u + math.sin(phi) * v)
        else:
            radial = math.cos(phi) * u + math.sin(phi) * v
            position = radial * 0.07 + normal * rng.uniform(-0.01, 0.01)
            q = _quaternion(-radial, normal)
        rows.append([*(float(x) for x in (*position, *q, spread, *plane)), pose, kind])
    return rows


def write_primitives_csv(path: Path, rows: list[list[object]]) -> Path:
    lines = [",".join(PRIMITIVE_COLUMNS)]
    lines += [",".join(repr(v) if isinstance(v, float) else str(v) for v in row) for row in rows]
    path.write_text("\n".join(lines) + "\n")
    return path


def make_primitives_csv(path: Path, n_rows: int = 150, seed: int = 0) -> Path:
    """A valid synthetic primitives CSV at `path`."""
    return write_primitives_csv(path, synthetic_primitive_rows(n_rows, seed))


@pytest.fixture
def primitives_csv(tmp_path: Path) -> Path:
    return make_primitives_csv(tmp_path / "synthetic.csv")


@pytest.fixture
def primitives_factory() -> Callable[..., Path]:
    return make_primitives_csv


@pytest.fixture
def rows_factory() -> Callable[..., list[list[object]]]:
    return synthetic_primitive_rows


TINY_PARAMS = 2_000
"""A small network for tests that exercise the pipeline rather than the model's quality."""


def tiny_config(**overrides: Any) -> TrainConfig:
    """A train config that runs in about a second: small network, few epochs."""
    base = replace(
        default_train_config(),
        target_params=TINY_PARAMS,
        max_epochs=40,
        eval_interval=5,
        warmup_epochs=5,
    )
    return replace(base, **overrides)


@pytest.fixture(scope="session")
def tiny_result(tmp_path_factory: pytest.TempPathFactory) -> TrainResult:
    """One tiny model trained on the synthetic set, shared by the export tests."""
    csv_path = make_primitives_csv(tmp_path_factory.mktemp("tiny") / "synthetic.csv")
    return train(load_primitives(csv_path), tiny_config())


@pytest.fixture
def config_factory() -> Callable[..., TrainConfig]:
    """`tiny_config` as a fixture (test modules do not import conftest: other test packages
    have one too)."""
    return tiny_config


@pytest.fixture
def csv_writer() -> Callable[[Path, list[list[object]]], Path]:
    return write_primitives_csv
