"""Plain factories for the worker, trainer and fault tests: a demo object in a database, and
candidate or primitive grasps on it that behave like real ones (most succeed, some do not)."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
from numpy.typing import NDArray
from sqlalchemy.orm import Session

from db.models import ObjectRecord, ObjectSource, Primitive, PrimitiveSource
from db.queue import add_candidates
from grasp import quaternion as quat
from grasp.objects import ObjectModel, load_asset

OBJECT_ID = "cinder_block"

DEMO_GRASP = (0.01, 0.0, 0.035, 1.0, 0.0, 0.0, 0.0, math.pi / 2)
"""`sim_worker.cli.DEMO_GRASPS["cinder_block"]`: from above in stable pose 0, spread pi/2,
fingers 1 and 2 on the side walls, finger 3 hooked in a hole (the hand 10 mm off centre, so
that finger 3 stands 11 mm clear of the hole's end wall). Succeeds in the trial."""

UPSIDE_DOWN_POSE = 2
"""The cinder block's stable pose lying on its top face: the demo grasp turned half a turn
about x of F_obj works there too (the block is symmetric)."""

VARIANT_OFFSET_M = 0.004
VARIANT_YAW_RAD = 0.05


def demo_object() -> ObjectModel:
    """The bundled cinder block, keeping only its stable poses 0 and 2 (resting on its bottom
    or its top face, where the demo grasp and its mirror image work), so that checks that
    spread grasps over the stable poses measure the model rather than unreachable poses."""
    obj = load_asset(OBJECT_ID)
    poses = tuple(p for p in obj.stable_poses if p.index in (0, UPSIDE_DOWN_POSE))
    return replace(obj, stable_poses=poses)


def add_demo_object(session: Session, obj: ObjectModel | None = None) -> ObjectRecord:
    row = ObjectRecord.from_model(obj or demo_object(), source=ObjectSource.ASSET)
    session.add(row)
    session.flush()
    return row


def demo_variants(
    n: int, seed: int = 0, stable_pose: int = 0, *, half_turns: bool = True
) -> NDArray[np.float64]:
    """`(n, 8)` grasps around the demo grasp: +-4 mm in x and y, +-3 deg about the vertical
    and, with `half_turns`, every other one turned half a turn (the hand works both ways
    round), for stable pose 0 or 2."""
    rng = np.random.default_rng(seed)
    out = np.tile(np.asarray(DEMO_GRASP, dtype=np.float64), (n, 1))
    offsets = rng.uniform(-VARIANT_OFFSET_M, VARIANT_OFFSET_M, (n, 2))
    yaw = rng.uniform(-VARIANT_YAW_RAD, VARIANT_YAW_RAD, n)
    if half_turns:
        yaw += math.pi * (np.arange(n) % 2)
    turns = quat.from_axis_angle(np.tile([0.0, 0.0, 1.0], (n, 1)), yaw)
    out[:, :3] = quat.rotate(turns, out[:, :3])  # the hand turns about the block's axis
    out[:, :2] += offsets
    out[:, 3:7] = quat.multiply(turns, out[:, 3:7])
    if stable_pose == UPSIDE_DOWN_POSE:
        flip = quat.from_axis_angle([1.0, 0.0, 0.0], math.pi)
        out[:, :3] = quat.rotate(np.tile(flip, (n, 1)), out[:, :3])
        out[:, 3:7] = quat.multiply(np.tile(flip, (n, 1)), out[:, 3:7])
    elif stable_pose != 0:
        raise ValueError("demo variants exist for stable poses 0 and 2")
    out[:, 3:7] = quat.canonical(out[:, 3:7])
    return out


def random_grasps(n: int, seed: int = 0) -> NDArray[np.float64]:
    """`(n, 8)` uniformly random grasps within 12 cm of the object: they mostly fail (the
    design's negative control), many of them fast (collision at the pre-grasp)."""
    rng = np.random.default_rng(seed)
    out = np.zeros((n, 8))
    out[:, :3] = rng.uniform(-0.12, 0.12, (n, 3))
    out[:, 3:7] = quat.canonical(quat.random_uniform(rng, n))
    out[:, 7] = rng.uniform(0.0, math.pi / 2, n)
    return out


def candidate_rows(
    obj: ObjectModel, n: int, seed: int = 0, random_share: float = 0.3
) -> tuple[NDArray[np.float64], list[int | None]]:
    """`(n, 12)` candidate rows and their stable poses, like a `validate: true` sample:
    demo variants in poses 0 and 2, and `random_share` random grasps; a third of the
    rows give only the table plane (stable pose None), as a free-plane request does."""
    rng = np.random.default_rng(seed)
    n_random = int(round(n * random_share))
    n_demo = n - n_random
    poses = [0 if i % 2 == 0 else UPSIDE_DOWN_POSE for i in range(n_demo)]
    grasps = np.zeros((n, 8))
    for pose in (0, UPSIDE_DOWN_POSE):
        idx = [i for i, p in enumerate(poses) if p == pose]
        grasps[idx] = demo_variants(len(idx), seed + pose, pose)
    grasps[n_demo:] = random_grasps(n_random, seed + 7)
    all_poses = poses + [int(rng.integers(0, 2)) * UPSIDE_DOWN_POSE for _ in range(n_random)]
    planes = np.array([obj.stable_pose(p).plane for p in all_poses])
    order = rng.permutation(n)
    rows = np.column_stack([grasps, planes])[order]
    named: list[int | None] = [
        None if i % 3 == 2 else all_poses[j] for i, j in enumerate(order.tolist())
    ]
    return rows, named


def add_candidate_rows(
    session: Session, obj: ObjectModel, n: int, seed: int = 0, max_attempts: int | None = None
) -> list[str]:
    rows, poses = candidate_rows(obj, n, seed)
    return add_candidates(
        session,
        OBJECT_ID,
        rows,
        origin="sample",
        stable_poses=poses,
        max_attempts=max_attempts,
    )


def add_demo_primitives(
    session: Session, obj: ObjectModel, n: int = 48, seed: int = 0, *, shift_m: float = 0.0
) -> int:
    """`n` primitives (demo variants without half turns, half in pose 0 and half in pose 2)
    with two grasp types;
    `shift_m` moves them all along x of F_obj (0.2 m: valid rows whose grasps miss)."""
    count = 0
    for pose in (0, UPSIDE_DOWN_POSE):
        grasps = demo_variants(n // 2, seed + pose, pose, half_turns=False)
        grasps[:, 0] += shift_m
        plane = np.asarray(obj.stable_pose(pose).plane)
        for i, g in enumerate(grasps):
            session.add(
                Primitive.from_vector(
                    OBJECT_ID,
                    np.concatenate([g, plane]),
                    source=PrimitiveSource.EXPERT,
                    stable_pose=pose,
                    grasp_type="top-a" if i % 2 == 0 else "top-b",
                )
            )
            count += 1
    session.flush()
    return count
