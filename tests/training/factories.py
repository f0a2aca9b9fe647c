"""Plain factories for the evaluation tests: primitives that succeed on a bundled asset, and a
tiny decoder trained on them.

The pulley's demo grasp (from above, spread pi/4, `sim_worker.cli.DEMO_GRASPS`) turned about
the pulley's axle in 30 degree steps succeeds in every one of the 12 positions in stable
pose 0, and so does its mirror image (a half-turn about x) in stable pose 1: 24 primitives.
"""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import numpy as np

from grasp import quaternion as quat
from grasp.objects import load_asset
from grasp.vector import Grasp
from sim_worker.cli import DEMO_GRASPS
from training.dataset import PrimitiveSet, primitives_from_arrays, write_primitives
from training.export import ExportedModel, export_decoder
from training.outcomes import PRIMITIVE, SAMPLE, labelled_from_arrays, write_labelled_csv
from training.train import TrainConfig, default_train_config, train

OBJECT = "pulley"
STEPS = 12


def pulley_primitives(steps: int = STEPS) -> PrimitiveSet:
    """`2 * steps` pulley primitives: the demo grasp turned about the axle, both poses."""
    obj = load_asset(OBJECT)
    demo = Grasp.parse(DEMO_GRASPS[OBJECT].grasp)
    flip = quat.from_axis_angle([1.0, 0.0, 0.0], math.pi)
    rows, poses, types = [], [], []
    for pose in (0, 1):
        plane = obj.stable_pose(pose).plane_array()
        for k in range(steps):
            turn = quat.from_axis_angle([0.0, 0.0, 1.0], 2.0 * math.pi * k / steps)
            p = quat.rotate(turn, np.asarray(demo.position))
            q = quat.multiply(turn, np.asarray(demo.quaternion))
            if pose == 1:
                p, q = quat.rotate(flip, p), quat.multiply(flip, q)
            rows.append([*p, *quat.canonical(q), demo.spread, *plane])
            poses.append(pose)
            types.append("rim_from_above")
    return primitives_from_arrays(np.asarray(rows), poses, types, source="pulley_test.csv")


def pulley_primitives_csv(path: Path) -> Path:
    write_primitives(path, pulley_primitives())
    return path


def tiny_train_config(**overrides: object) -> TrainConfig:
    """Trains in about a second (small network, few epochs): pipeline tests, not quality."""
    base = replace(
        default_train_config(),
        target_params=2_000,
        max_epochs=40,
        eval_interval=5,
        warmup_epochs=5,
    )
    return replace(base, **overrides)  # type: ignore[arg-type]


def tiny_pulley_decoder(out: Path, latent_size: int = 2) -> ExportedModel:
    """A tiny decoder (and its model card) for the pulley, written to `out`."""
    result = train(pulley_primitives(), tiny_train_config(latent_size=latent_size))
    return export_decoder(result, out, OBJECT)


def pulley_trials_csv(path: Path) -> Path:
    """Labelled trials on the pulley: its test primitives succeed, the same grasps 10 cm
    higher (out of reach) fail."""
    primitives = pulley_primitives()
    lifted = primitives.grasps.copy()
    lifted[:, 2] += np.where(primitives.stable_poses == 0, 0.1, -0.1)
    rng = np.random.default_rng(0)
    jitter = primitives.grasps.copy()
    jitter[:, :3] += rng.normal(0.0, 0.002, (len(primitives), 3))
    jitter[:, 3:7] = quat.canonical(quat.normalize(jitter[:, 3:7]))
    grasps = np.vstack(
        [primitives.grasps, jitter, lifted, lifted + [0.0, 0.0, 0.01, 0, 0, 0, 0, 0]]
    )
    planes = np.vstack([primitives.planes] * 4)
    poses = np.concatenate([primitives.stable_poses] * 4)
    n = len(primitives)
    success = np.concatenate([np.ones(2 * n, bool), np.zeros(2 * n, bool)])
    origins = [PRIMITIVE] * n + [SAMPLE] * (3 * n)
    labelled = labelled_from_arrays(
        grasps, planes, success, stable_poses=poses, origins=origins, source="test trials"
    )
    write_labelled_csv(path, labelled)
    return path
