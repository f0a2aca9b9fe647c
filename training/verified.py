"""Verified grasps: successful trials the HGG trains on beside the human primitives.

The paper trains on about 150 human-chosen primitives, and its prior samples that land
between grasp types fail. The system runs thousands of trials per object (seeding, the
evaluator's trial files, validated samples, mining rounds), and every successful one is a
grasp the simulator has shown to hold. Training on them as well fills the latent space
between and around the primitives with grasps that work (README, "Verified grasps"):

- every successful trial is a candidate, whatever produced it;
- candidates are taken in an order drawn from `seed` and kept unless they are a near-copy
  (within `min_distance_m`, `min_angle_deg` in orientation and in spread, same stable pose)
  of a primitive or of a grasp kept before, up to `max_grasps`;
- the primitives are repeated `primitive_repeat` times in the training rows, so that a
  thousand or more verified grasps do not drown the 150 the operator chose (reconstruction
  is measured, and gated, on the primitives alone: `training.train`).

Pure numpy: no torch here.
"""

from __future__ import annotations

import hashlib
from dataclasses import asdict, dataclass, fields
from typing import Any

import numpy as np

from grasp.primitives import PrimitiveSet
from grasp.vector import near_copies
from training.outcomes import LabelledSet

VERIFIED_TYPE = "verified"
"""The grasp type of verified grasps among the training rows."""


@dataclass(frozen=True)
class VerifiedConfig:
    primitive_repeat: int = 6
    """Measured with 933 verified bent-pipe grasps (README, "Verified grasps"): with 6
    steps an epoch, the primitives three times in the rows reconstruct at 3.94 mm and
    1.39 deg, six times at 3.12 mm and 1.05 deg; with 12 steps, three times 3.44 mm, six
    times 2.26 mm and 0.90 deg, with the same raw share (70.5 and 70.2 %)."""
    min_distance_m: float = 0.005
    min_angle_deg: float = 5.0
    max_grasps: int = 1500
    seed: int = 0

    def to_json(self) -> dict[str, Any]:
        return asdict(self)


def verified_config_from(record: dict[str, Any]) -> VerifiedConfig:
    """The config a recorded `VerifiedGrasps.record()` was made with (unknown keys ignored)."""
    known = {f.name for f in fields(VerifiedConfig)}
    return VerifiedConfig(**{k: v for k, v in record.get("config", {}).items() if k in known})


@dataclass(frozen=True, eq=False)
class VerifiedGrasps:
    grasps: np.ndarray
    """(M, 8) canonical grasps, F_obj."""
    planes: np.ndarray
    """(M, 4) their table planes."""
    stable_poses: np.ndarray
    config: VerifiedConfig
    successes: int
    """Successful trials among the candidates, before the near-copies were dropped."""
    source: str

    def __len__(self) -> int:
        return int(self.grasps.shape[0])

    @property
    def sha256(self) -> str:
        rows = np.round(np.column_stack([self.grasps, self.planes]), 9) + 0.0
        data = rows.tobytes() + np.asarray(self.stable_poses, dtype=np.int64).tobytes()
        return hashlib.sha256(data).hexdigest()

    def record(self) -> dict[str, Any]:
        """What a model card and the decoder's metadata say of them (and a retrain reuses)."""
        return {
            "grasps": len(self),
            "successes": self.successes,
            "sha256": self.sha256,
            "source": self.source,
            "config": self.config.to_json(),
        }


def check_verified_config(config: VerifiedConfig) -> VerifiedConfig:
    if config.primitive_repeat < 1 or config.max_grasps < 0:
        raise ValueError("primitive_repeat must be >= 1 and max_grasps >= 0")
    if not (config.min_distance_m >= 0.0 and config.min_angle_deg >= 0.0):
        raise ValueError("min_distance_m and min_angle_deg must be >= 0")
    return config


def verified_grasps(
    trials: LabelledSet, primitives: PrimitiveSet, config: VerifiedConfig | None = None
) -> VerifiedGrasps:
    """The successful `trials` that are not near-copies of the `primitives` or of each
    other (module doc), in an order drawn from `config.seed`."""
    config = check_verified_config(config or VerifiedConfig())
    ok = np.flatnonzero(trials.success)
    order = ok[np.random.default_rng(config.seed).permutation(ok.size)]
    # Per stable pose, its primitives then the grasps kept so far, in a buffer sized for all.
    buffers: dict[int, np.ndarray] = {}
    counts: dict[int, int] = {}
    for pose in np.unique(np.concatenate([primitives.stable_poses, trials.stable_poses])):
        own = primitives.grasps[primitives.stable_poses == pose]
        room = own.shape[0] + int(np.sum(trials.stable_poses[ok] == pose))
        buffers[int(pose)] = np.empty((room, 8))
        buffers[int(pose)][: own.shape[0]] = own
        counts[int(pose)] = own.shape[0]
    chosen: list[int] = []
    for i in order:
        if len(chosen) >= config.max_grasps:
            break
        g = trials.grasps[i]
        pose = int(trials.stable_poses[i])
        kept = buffers[pose][: counts[pose]]
        if near_copies(
            g, kept, min_distance_m=config.min_distance_m, min_angle_deg=config.min_angle_deg
        ).any():
            continue
        chosen.append(int(i))
        buffers[pose][counts[pose]] = g
        counts[pose] += 1
    idx = np.asarray(chosen, dtype=np.int64)
    return VerifiedGrasps(
        grasps=trials.grasps[idx],
        planes=trials.planes[idx],
        stable_poses=trials.stable_poses[idx],
        config=config,
        successes=int(ok.size),
        source=trials.source,
    )


def training_rows(primitives: PrimitiveSet, verified: VerifiedGrasps | None) -> PrimitiveSet:
    """The rows the HGG trains on: `primitives` alone, or repeated `primitive_repeat` times
    followed by the verified grasps (grasp type `VERIFIED_TYPE`)."""
    if verified is None or len(verified) == 0:
        return primitives
    k = verified.config.primitive_repeat
    return PrimitiveSet(
        grasps=np.concatenate([np.tile(primitives.grasps, (k, 1)), verified.grasps]),
        planes=np.concatenate([np.tile(primitives.planes, (k, 1)), verified.planes]),
        stable_poses=np.concatenate(
            [np.tile(primitives.stable_poses, k), verified.stable_poses]
        ).astype(primitives.stable_poses.dtype),
        grasp_types=primitives.grasp_types * k + (VERIFIED_TYPE,) * len(verified),
        source=f"{primitives.source} x{k} + {len(verified)} verified",
    )
