"""Finger clearances through autograd: the deciding-plane form vs every plane's max and min.

A critic with the finger-clearance features (`training.evaluator.finger_clearance_features`)
is differentiated at every refinement step (`training.refine`), for 256 prior samples. Its
value for each finger point is `min over hulls of max over their faces of n . p + d`. The
baseline takes that max and min over the whole `(N, P, H, F)` tensor of distances with
autograd, as the code did before session 9; the measured form finds each point's deciding
plane without gradient, in cache-sized blocks, and differentiates that plane's distance
only. Both run forward and backward on the same grasps of each bundled object (the first
`--rows` of its bundled trial file), one thread, in alternating blocks of calls so that both
see the same machine load; the medians and their ratio are one JSON line, and the values of
the two are checked to agree.

    .venv/bin/python bench/finger_clearance.py [--repeats 60] [--rows 256]
"""

from __future__ import annotations

import json
import statistics
import sys
import time
from pathlib import Path
from typing import Any

OBJECTS = ("pulley", "bent_pipe", "cinder_block")
BLOCK = 10
WARMUP = 2


def run(repeats: int, rows: int) -> dict[str, Any]:
    import numpy as np
    import torch

    from grasp.finger_clearance import CLEARANCE_CAP_M, hull_planes, point_coefficients
    from grasp.objects import TRIALS_DIR, load_asset
    from training import evaluator
    from training.outcomes import load_labelled_csv

    torch.set_num_threads(1)
    points = torch.tensor(np.stack(point_coefficients()), dtype=torch.float32)

    def dense(grasp: torch.Tensor, planes: torch.Tensor) -> torch.Tensor:
        """The baseline: max and min over every point-plane distance, with autograd."""
        world = evaluator._finger_world_points(grasp, points)
        h, f = planes.shape[0], planes.shape[1]
        flat = planes.reshape(h * f, 4)
        signed = world @ flat[:, 0:3].T + flat[:, 3].reshape(1, 1, h * f)
        per_point = signed.reshape(-1, points.shape[1], h, f).max(dim=3).values.min(dim=2).values
        per_finger = per_point.reshape(-1, 3, per_point.shape[1] // 3).amin(dim=2)
        per_finger = per_finger.clamp_max(CLEARANCE_CAP_M)
        return torch.cat([per_finger, per_finger.amin(dim=1, keepdim=True)], dim=1)

    def blocked(grasp: torch.Tensor, planes: torch.Tensor) -> torch.Tensor:
        return evaluator.finger_clearance_features(grasp, planes, points)

    results: dict[str, Any] = {}
    for name in OBJECTS:
        obj = load_asset(name)
        planes = torch.tensor(hull_planes(obj.hulls), dtype=torch.float32)
        grasps = load_labelled_csv(TRIALS_DIR / f"{name}.csv").grasps[:rows]
        base = torch.tensor(grasps, dtype=torch.float32)
        with torch.no_grad():
            gap = float((blocked(base, planes) - dense(base, planes)).abs().max())
        times: dict[str, list[int]] = {"dense": [], "blocked": []}
        for _ in range(max(1, repeats // BLOCK)):
            for label, fn in (("dense", dense), ("blocked", blocked)):
                for i in range(BLOCK + WARMUP):
                    grasp = base.clone().requires_grad_(True)
                    t0 = time.perf_counter_ns()
                    fn(grasp, planes).sum().backward()
                    if i >= WARMUP:
                        times[label].append(time.perf_counter_ns() - t0)
        dense_ms = statistics.median(times["dense"]) / 1e6
        blocked_ms = statistics.median(times["blocked"]) / 1e6
        results[name] = {
            "hull_planes": int(planes.shape[0] * planes.shape[1]),
            "dense_median_ms": round(dense_ms, 2),
            "blocked_median_ms": round(blocked_ms, 2),
            "dense_over_blocked": round(dense_ms / blocked_ms, 2),
            "max_abs_difference_m": gap,
        }
    return {
        "bench": "finger_clearance",
        "rows": rows,
        "threads": 1,
        "repeats": repeats,
        "objects": results,
        "versions": {"torch": torch.__version__},
    }


def main(argv: list[str] | None = None) -> int:
    from training.cli import OneLineParser  # one-line usage errors, exit 2

    parser = OneLineParser(prog="bench/finger_clearance.py", description=__doc__.split("\n\n")[0])
    parser.add_argument("--repeats", type=int, default=60, help="timed calls per form and object")
    parser.add_argument("--rows", type=int, default=256, help="grasps per call (a prior batch)")
    args = parser.parse_args(argv)
    if args.repeats < 1 or not 1 <= args.rows <= 3000:
        parser.error("need --repeats >= 1 and 1 <= --rows <= 3000")
    print(json.dumps(run(args.repeats, args.rows)))
    return 0


if __name__ == "__main__":
    # Run as a script from the repository: make the project's packages importable.
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
    raise SystemExit(main())
