"""Offscreen pictures of trials and objects (MuJoCo's renderer through EGL).

MuJoCo picks its OpenGL backend when it is first imported, so a process that renders must
have `MUJOCO_GL=egl` in its environment before `import mujoco` (`python -m sim_worker` and
`assets/render.py` set it; so does the Makefile).
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

import mujoco
import numpy as np
from numpy.typing import NDArray
from PIL import Image, ImageDraw

from grasp.objects import ObjectModel
from grasp.vector import Grasp
from sim_worker.trial import PHASES, TrialOutcome, TrialRunner

FRAME_SIZE_PX = (320, 240)
"""One frame of a trial strip (width, height)."""

OBJECT_IMAGE_SIZE_PX = (480, 360)
CAMERA_DISTANCE_M = 0.55
CAMERA_AZIMUTH_DEG = 135.0
CAMERA_ELEVATION_DEG = -22.0
LABEL_RGB = (20, 20, 20)

Image8 = NDArray[np.uint8]


class RenderError(RuntimeError):
    """Offscreen rendering is not available in this process."""


def _renderer(model: mujoco.MjModel, size: tuple[int, int]) -> mujoco.Renderer:
    width, height = size
    try:
        return mujoco.Renderer(model, height=height, width=width)
    except Exception as exc:  # MuJoCo raises FatalError or RuntimeError without a GL context
        backend = os.environ.get("MUJOCO_GL", "unset")
        raise RenderError(
            f"offscreen rendering failed (MUJOCO_GL={backend}; set MUJOCO_GL=egl before "
            f"mujoco is imported): {exc}"
        ) from exc


def _camera(lookat: NDArray[np.float64], distance_m: float) -> mujoco.MjvCamera:
    cam = mujoco.MjvCamera()
    cam.type = mujoco.mjtCamera.mjCAMERA_FREE
    cam.lookat[:] = lookat
    cam.distance = distance_m
    cam.azimuth = CAMERA_AZIMUTH_DEG
    cam.elevation = CAMERA_ELEVATION_DEG
    return cam


@dataclass
class FrameRecorder:
    """A `TrialObserver` that renders one frame at the end of each trial phase."""

    runner: TrialRunner
    size: tuple[int, int] = FRAME_SIZE_PX
    frames: list[tuple[str, Image8]] = field(default_factory=list)

    def __post_init__(self) -> None:
        self._renderer = _renderer(self.runner.model, self.size)

    def phase(self, name: str, model: mujoco.MjModel, data: mujoco.MjData) -> None:
        obj = data.xipos[self.runner.scene.object.body] if self.runner.scene.object else None
        grip = data.site_xpos[self.runner.scene.gripper.grip_site]
        lookat = grip if obj is None else 0.5 * (np.asarray(obj) + np.asarray(grip))
        self._renderer.update_scene(data, camera=_camera(np.asarray(lookat), CAMERA_DISTANCE_M))
        self.frames.append((name, np.array(self._renderer.render())))

    def chunk(self, model: mujoco.MjModel, data: mujoco.MjData, nstep: int) -> None:
        return None

    def close(self) -> None:
        self._renderer.close()


def _label(image: Image.Image, text: str) -> None:
    draw = ImageDraw.Draw(image)
    draw.rectangle((0, 0, image.width, 16), fill=(255, 255, 255))
    draw.text((4, 2), text, fill=LABEL_RGB)


def compose_strip(frames: list[tuple[str, Image8]], caption: str) -> Image.Image:
    """Frames side by side, each labelled with its phase; the caption under them."""
    if not frames:
        raise ValueError("no frames to compose")
    height, width = frames[0][1].shape[:2]
    strip = Image.new("RGB", (width * len(frames), height + 18), (255, 255, 255))
    for i, (name, pixels) in enumerate(frames):
        tile = Image.fromarray(pixels)
        _label(tile, name)
        strip.paste(tile, (i * width, 0))
    ImageDraw.Draw(strip).text((4, height + 3), caption, fill=LABEL_RGB)
    return strip


def render_trial(
    runner: TrialRunner, stable_pose: int, grasp: Grasp, path: Path, seed: int = 0
) -> TrialOutcome:
    """Run a trial and write a PNG strip of its phases (pre-grasp ... held) to `path`.

    A trial that ends early shows the phases it reached. The outcome equals that of the same
    trial without rendering (rendering only reads the state)."""
    recorder = FrameRecorder(runner)
    try:
        outcome = runner.run(stable_pose, grasp, seed=seed, observer=recorder)
    finally:
        recorder.close()
    reached = [n for n, _ in recorder.frames]
    missing = [p for p in PHASES if p not in reached]
    caption = f"{runner.obj.name} pose {stable_pose}: {outcome.reason}"
    if missing:
        caption += f" (ended before: {', '.join(missing)})"
    compose_strip(recorder.frames, caption).save(path, format="PNG")
    return outcome


def render_object(
    obj: ObjectModel, stable_pose: int, path: Path, size: tuple[int, int] = OBJECT_IMAGE_SIZE_PX
) -> None:
    """A still of `obj` settled in `stable_pose` on the table (the hand parked out of view)."""
    runner = TrialRunner(obj)
    settled = runner.settled_qpos(stable_pose)
    model, data = runner.model, runner.data
    mujoco.mj_resetData(model, data)
    index = runner.scene.object
    if index is None:
        raise RuntimeError("the trial scene has no object")
    data.qpos[index.qpos : index.qpos + 7] = settled
    hand = runner.scene.gripper
    data.mocap_pos[hand.mocap] = (0.0, 0.0, 5.0)
    data.qpos[hand.hand_qpos : hand.hand_qpos + 3] = (0.0, 0.0, 5.0)
    mujoco.mj_forward(model, data)
    extent = float(np.max(obj.extents_m))
    renderer = _renderer(model, size)
    try:
        camera = _camera(np.asarray(data.xipos[index.body]), max(0.25, 3.2 * extent))
        renderer.update_scene(data, camera=camera)
        image = Image.fromarray(np.array(renderer.render()))
    finally:
        renderer.close()
    _label(image, f"{obj.name}, stable pose {stable_pose}")
    image.save(path, format="PNG")
