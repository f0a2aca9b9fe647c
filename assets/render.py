"""Render one still per demo object and stable pose: the object settled on the table in
MuJoCo (offscreen, EGL), neutral light, written to `assets/images/<name>_pose<k>.png`.

    .venv/bin/python assets/render.py [--object NAME ...] [--out DIR]
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")  # before mujoco is imported (sim_worker.render)

import argparse  # noqa: E402
import logging  # noqa: E402
import sys  # noqa: E402
from pathlib import Path  # noqa: E402

from grasp.objects import asset_names, load_asset  # noqa: E402

IMAGES_DIR = Path(__file__).resolve().parent / "images"
DEMO_OBJECTS = ("bent_pipe", "pulley", "cinder_block")

log = logging.getLogger("assets.render")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="Render the demo objects in their stable poses.")
    parser.add_argument("--object", action="append", metavar="NAME", help="object (repeatable)")
    parser.add_argument("--out", type=Path, default=IMAGES_DIR, help="output directory")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    names = args.object or [n for n in DEMO_OBJECTS if n in asset_names()]
    unknown = sorted(set(names) - set(asset_names()))
    if unknown:
        print(f"render.py: error: unknown object(s): {', '.join(unknown)}", file=sys.stderr)
        return 2
    from sim_worker.render import render_object

    args.out.mkdir(parents=True, exist_ok=True)
    for name in names:
        obj = load_asset(name)
        for pose in obj.stable_poses:
            path = args.out / f"{name}_pose{pose.index}.png"
            render_object(obj, pose.index, path)
            log.info("wrote %s (p = %.3f)", path, pose.probability)
    return 0


if __name__ == "__main__":
    sys.exit(main())
