"""Build the expert primitive sets `assets/primitives/<object>.csv` (design.md section 7).

    .venv/bin/python assets/primitives.py [--object NAME ...] [--processes 2] [--target 135]
        [--robustness-trials 4] [--min-robustness 0.75]

(about 9 min for the three objects with 2 processes, session 26: 3448 trials, then 4
perturbed trials for each of the 1747 successes)

This is what an operator does in the paper's "one hour of expert work", written down as data:
for each object, a table of NAMED grasp types (`GRASP_TYPES`), each placed in the stable poses
it suits (`Placement`: where F_grip's origin goes, the approach direction, which way the fixed
finger faces) with the variants an operator would try (`Variants`: offsets along the part,
turns about the approach axis, depths along it, spreads from the paper's four values). Every
variant runs in the real trial (`sim_worker.trial.run_trials`); only successes are kept, and
only the robust ones among them (`sim_worker.quality`: at least `MIN_ROBUSTNESS` of
`ROBUSTNESS_TRIALS` perturbed trials succeed; a group short of `MIN_GROUP_ROWS` robust ones
is topped up with its most robust successes). Of those, a spread-out subset (farthest-point
sampling over position, orientation and spread, `sim_worker.seed.diverse_subset`) of about
`--target` rows per object, shared evenly between the (stable pose, grasp type) groups, is
written.

Requirements checked on every run (and by `tests/assets/test_primitives.py` on the committed
files): every stable pose present, at least 4 grasp types, at least 3 of the 4 spread values,
120-150 rows. The trial is deterministic, so every written row succeeds when re-run.

Frames are the assets' own (`assets/objects/<name>/object.json`, `properties.frame`);
positions below are in millimetres where the name says `_mm` and converted once.
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")  # mujoco picks its GL backend at import

import itertools  # noqa: E402
import logging  # noqa: E402
import math  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from collections import Counter  # noqa: E402
from collections.abc import Sequence  # noqa: E402
from dataclasses import dataclass, field, replace  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
from numpy.typing import NDArray  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:  # run as a script from anywhere
    sys.path.insert(0, str(ROOT))

from grasp import quaternion as quat  # noqa: E402
from grasp.clearance import clears_table  # noqa: E402
from grasp.gripper import SPREAD_PRIMITIVE_VALUES_RAD  # noqa: E402
from grasp.objects import PRIMITIVES_DIR, ObjectModel  # noqa: E402
from grasp.primitives import PrimitiveSet, primitives_from_arrays  # noqa: E402
from grasp.vector import Grasp  # noqa: E402
from sim_worker.cli import OneLineParser  # noqa: E402

FloatArray = NDArray[np.float64]
Vec3 = tuple[float, float, float]

log = logging.getLogger("assets.primitives")

MM = 0.001
"""Metres per millimetre."""

SPREAD = dict(zip(("0", "pi/6", "pi/4", "pi/2"), SPREAD_PRIMITIVE_VALUES_RAD, strict=True))
"""The paper's four spread values (section 3.1), by the names the tables below use."""

ALL_SPREADS = tuple(SPREAD)

TARGET_ROWS = 135
"""Rows per object: the paper's sets have 118 (pulley) to 145 (bent pipe)."""

ROWS_RANGE = (120, 150)
MIN_GRASP_TYPES = 4
MIN_SPREAD_VALUES = 3

ROBUSTNESS_TRIALS = 4
"""Perturbed trials per successful variant (`sim_worker.quality`: friction and mass x0.8-1.2,
the object +-3 mm and +-2 deg off its pose, a different shake direction each)."""

MIN_ROBUSTNESS = 0.75
"""A success is kept only when at least this share of its perturbed trials also succeed: a
grasp that works only at its exact pose is one an operator would not teach, and a decoder
that lands a few millimetres off it fails (measured: 8 mm / 3 deg off the old pulley
primitives, 55 of 135 still succeeded)."""

MIN_GROUP_ROWS = 4
"""A (stable pose, grasp type) group with fewer robust successes than this is topped up with
its most robust remaining successes, so that every pose and type stays in the set."""


@dataclass(frozen=True)
class Placement:
    """Where a grasp type's nominal variant puts the hand in one stable pose (F_obj).

    `centre_mm` is the point on the part the grasp aims at; F_grip's origin stands
    `standoff_mm` back from it along the approach (the origin is 50 mm in front of the palm,
    so a standoff of 50 mm puts the palm 100 mm from the aim point). `approach` is the
    gripper's +z; `"down"` means straight down onto the table (minus the stable pose's plane
    normal). `finger_axis` is the gripper's +x, from the fixed finger 3 towards the spreading
    fingers 1 and 2 (made orthogonal to the approach)."""

    stable_pose: int
    centre_mm: Vec3
    standoff_mm: float
    finger_axis: Vec3
    slide_axis: Vec3 = (0.0, 0.0, 0.0)
    """The direction "along the part" here, for `Variants.slides_mm` (normalised)."""
    approach: Vec3 | str = "down"


@dataclass(frozen=True)
class Variants:
    """What an operator varies around a placement; every combination is one candidate.

    - `slides_mm` along the placement's `slide_axis`: the same grasp further along the part;
    - `orbits_deg` about the line through `orbit_centre_mm` along `orbit_axis` (F_obj): the
      aim point and finger axis carried around a round part (a rim, a bend); a `"down"`
      approach stays straight down;
    - `turns_deg` about the approach axis;
    - `tilts_deg` about the hand's own y axis, pivoting on the aim point;
    - `depths_mm` along the approach (positive: closer to the part);
    - `spreads`, named values of `SPREAD`.
    """

    spreads: tuple[str, ...] = ALL_SPREADS
    slides_mm: tuple[float, ...] = (0.0,)
    orbit_axis: Vec3 = (0.0, 0.0, 1.0)
    orbit_centre_mm: Vec3 = (0.0, 0.0, 0.0)
    orbits_deg: tuple[float, ...] = (0.0,)
    turns_deg: tuple[float, ...] = (0.0,)
    tilts_deg: tuple[float, ...] = (0.0,)
    depths_mm: tuple[float, ...] = (0.0,)

    @property
    def count(self) -> int:
        return math.prod(
            len(v)
            for v in (
                self.spreads, self.slides_mm, self.orbits_deg, self.turns_deg,
                self.tilts_deg, self.depths_mm,
            )
        )


@dataclass(frozen=True)
class GraspType:
    """A named grasp an operator would teach, placed in the stable poses it suits."""

    name: str
    description: str
    placements: tuple[Placement, ...]
    variants: Variants = field(default_factory=Variants)


def _flip(v: Vec3, axis: int) -> Vec3:
    out = list(v)
    out[axis] = -out[axis]
    return (out[0], out[1], out[2])


def mirrored(placement: Placement, stable_pose: int, axis: int) -> Placement:
    """The same placement for the stable pose that is this one's mirror image through the
    object's plane `axis = 0` (x = 0), `1` (y = 0) or `2` (z = 0). The hand is symmetric
    about its own x-z plane, so reflecting its approach and finger axes gives the
    mirror-image grasp."""
    approach = (
        placement.approach
        if isinstance(placement.approach, str)
        else _flip(placement.approach, axis)
    )
    return Placement(
        stable_pose,
        _flip(placement.centre_mm, axis),
        placement.standoff_mm,
        _flip(placement.finger_axis, axis),
        _flip(placement.slide_axis, axis),
        approach,
    )


def with_mirror(placement: Placement, stable_pose: int, axis: int) -> tuple[Placement, ...]:
    """`placement` and its mirror image for `stable_pose`."""
    return placement, mirrored(placement, stable_pose, axis)


def tilted(down: Vec3, toward: Vec3, tilt_deg: float) -> Vec3:
    """`down` tilted by `tilt_deg` so that the hand comes in from the `toward` side."""
    t = math.radians(tilt_deg)
    return (
        math.cos(t) * down[0] - math.sin(t) * toward[0],
        math.cos(t) * down[1] - math.sin(t) * toward[1],
        math.cos(t) * down[2] - math.sin(t) * toward[2],
    )


X: Vec3 = (1.0, 0.0, 0.0)
Y: Vec3 = (0.0, 1.0, 0.0)
Z: Vec3 = (0.0, 0.0, 1.0)
MINUS_X: Vec3 = (-1.0, 0.0, 0.0)
MINUS_Y: Vec3 = (0.0, -1.0, 0.0)


# ------------------------------------------------------------------------------ pulley
# F_obj: origin at the wheel's centre, z along the axle, mid-plane z = 0; 100 mm across,
# 30 mm wide (faces at z = +-15 mm), 35 mm hub, web recessed 9 mm. Pose 1 rests on its -z
# face (up is +z), pose 0 on its +z face: the mirror image through z = 0. The wheel is round,
# so "further along the part" is an orbit about the axle (8 places, 45 deg apart).

PULLEY_TOP_MM = (0.0, 0.0, 15.0)
"""Centre of the upper face in pose 1."""

PULLEY_AROUND = Variants(orbits_deg=(0.0, 45.0, 90.0, 135.0, 180.0, 225.0, 270.0, 315.0))

PULLEY_TYPES = (
    GraspType(
        "rim_three_finger",
        "from above, the palm over the axle, fingers 1 and 2 and finger 3 spaced around the "
        "rim (spread pi/6 or pi/4)",
        with_mirror(Placement(1, PULLEY_TOP_MM, 55.0, X, slide_axis=X), 0, axis=2),
        replace(
            PULLEY_AROUND,
            spreads=("pi/6", "pi/4"),
            slides_mm=(-20.0, -10.0, 0.0, 10.0, 20.0),
            depths_mm=(5.0, -5.0),
        ),
    ),
    GraspType(
        "rim_opposed",
        "from above, the palm over the axle, spread pi/2: fingers 1 and 2 face each other "
        "across the rim, finger 3 closes between them",
        with_mirror(Placement(1, PULLEY_TOP_MM, 55.0, X, slide_axis=X), 0, axis=2),
        replace(
            PULLEY_AROUND, spreads=("pi/2",), slides_mm=(-10.0, 0.0, 10.0), depths_mm=(5.0, -5.0)
        ),
    ),
    GraspType(
        "rim_offset_pinch",
        "from above, the palm 35 mm off the axle and turned 135 deg from it, spread 0 or "
        "pi/6: finger 3 pinches the near rim against fingers 1 and 2 on the far rim",
        with_mirror(Placement(1, (35.0, 0.0, 15.0), 55.0, X), 0, axis=2),
        replace(
            PULLEY_AROUND, spreads=("0", "pi/6"), turns_deg=(135.0, 225.0), depths_mm=(5.0, -5.0)
        ),
    ),
    GraspType(
        "rim_side_pinch",
        "from the side, the approach 65 deg off vertical: finger 3 under the hand on the top "
        "face, fingers 1 and 2 pinch the rim's edge from outside (spread pi/2)",
        with_mirror(
            Placement(
                1, (30.0, 0.0, 15.0), 40.0, X, slide_axis=X,
                approach=tilted((0.0, 0.0, -1.0), X, 65.0),
            ),
            0,
            axis=2,
        ),
        replace(
            PULLEY_AROUND,
            spreads=("pi/2",),
            slides_mm=(-10.0, 0.0, 10.0),
            tilts_deg=(-5.0, 5.0),
            depths_mm=(5.0, -5.0),
        ),
    ),
)


# ------------------------------------------------------------------------- cinder block
# F_obj: origin at the block's centre, x along the 160 mm length, y across the 80 mm width,
# z along the 80 mm height and the two 50 mm square through holes (centred at x = +-35 mm).
# Side walls 15 mm, webs 20 mm. Poses: 0 on its -z face (holes vertical, up +z), 2 its
# mirror through z = 0; 1 on its -y side wall (holes horizontal, up +y), 3 its mirror through
# y = 0; 4 standing on its +x end (up -x), 5 its mirror through x = 0. F_grip's origin
# goes to the top face (standoff 0): the palm stands 50 mm above it.

BLOCK_VARIANTS = Variants(
    slides_mm=(-10.0, 0.0, 10.0), turns_deg=(-10.0, 0.0, 10.0), depths_mm=(5.0, -5.0)
)

# What the open hand fits (grasp.gripper): at spread 0 the fixed finger and the spreading
# pair stand 100 mm apart, 82 mm clear between their pads, and at pi/6 75 mm; at pi/2 the
# pair faces each other 132 mm clear. So the block's 80 mm is no grasp across at spread 0
# or pi/6 (a millimetre to spare, less than the trial's 3 mm perturbations): with rigid
# contacts those fingers land on the top face. Grasps across 80 mm use the pair at pi/4 or
# pi/2, with the fixed finger set off the block's edge (the hand 10-20 mm off centre), or
# come in from the side; the grasps down the holes use the 50 mm holes and the walls.
STANDING_VARIANTS = Variants(
    spreads=("pi/4", "pi/2"),
    slides_mm=(-20.0, -15.0, -10.0),
    turns_deg=(-5.0, 0.0, 5.0),
    depths_mm=(-10.0, -5.0, 5.0),
)
"""The two grasps of the block standing on an end: turned by 10 deg, the pair slips or the
fixed finger meets the top."""

BLOCK_TYPES = (
    GraspType(
        "across_width",
        "standing on an end, from above: fingers 1 and 2 (spread pi/4 or pi/2) on the two "
        "long side faces, finger 3 closing from beyond a hole face (the hand 10-20 mm off "
        "centre, so that it clears the edge)",
        with_mirror(Placement(4, (-80.0, 0.0, 0.0), 0.0, Z, slide_axis=Z), 5, axis=0),
        STANDING_VARIANTS,
    ),
    GraspType(
        "across_hole_faces",
        "standing on an end, from above: fingers 1 and 2 (spread pi/4 or pi/2) on the two "
        "faces where the holes open, finger 3 closing from beyond a long side face",
        with_mirror(Placement(4, (-80.0, 0.0, 0.0), 0.0, Y, slide_axis=Y), 5, axis=0),
        STANDING_VARIANTS,
    ),
    GraspType(
        "end_web",
        "from above over an end: finger 3 down the hole, fingers 1 and 2 outside on the end "
        "face, squeezing the end web",
        (
            *with_mirror(Placement(0, (70.0, 0.0, 40.0), 0.0, X, slide_axis=X), 2, axis=2),
            *with_mirror(Placement(0, (-70.0, 0.0, 40.0), 0.0, MINUS_X, slide_axis=X), 2, axis=2),
        ),
        BLOCK_VARIANTS,
    ),
    GraspType(
        "side_wall",
        "from above over a side wall: finger 3 down a hole, fingers 1 and 2 outside on the "
        "long face, squeezing the 15 mm wall",
        (
            *with_mirror(Placement(0, (35.0, 35.0, 40.0), 0.0, Y, slide_axis=Y), 2, axis=2),
            *with_mirror(Placement(0, (-35.0, 35.0, 40.0), 0.0, Y, slide_axis=Y), 2, axis=2),
        ),
        replace(BLOCK_VARIANTS, spreads=("0", "pi/6", "pi/4"), slides_mm=(-5.0, 0.0, 5.0)),
    ),
    GraspType(
        "end_side",
        "lying on a side wall, from the side onto an end face (the palm upright, 55-60 mm "
        "above the table): finger 3 closes down onto the top, fingers 1 and 2 (spread pi/2) "
        "on the two faces where the holes open",
        (
            *with_mirror(
                Placement(1, (-80.0, 20.0, 0.0), 0.0, MINUS_Y, slide_axis=Y, approach=X),
                3,
                axis=1,
            ),
            *with_mirror(
                Placement(1, (80.0, 20.0, 0.0), 0.0, MINUS_Y, slide_axis=Y, approach=MINUS_X),
                3,
                axis=1,
            ),
        ),
        Variants(
            spreads=("pi/2",),
            slides_mm=(-5.0, 0.0),
            turns_deg=(-10.0, 0.0, 10.0),
            depths_mm=(0.0, 10.0, 20.0),
        ),
    ),
)


# ---------------------------------------------------------------------------- bent pipe
# F_obj: origin where the two socket axes meet; socket A along +x (collar from x = 55 to
# 85 mm), socket B along +y; the bend (42 mm body) lies in the plane z = 0 with its centre
# of curvature at (55, 55, 0) mm and a 55 mm centreline radius. Pose 0 lies with +z up
# (tilted 13 deg by the collars), pose 1 is its mirror image through z = 0. Along the bend
# is an orbit about the bend's axis; the concave side faces the centre of curvature.

PIPE_BEND_CENTRE_MM = (55.0, 55.0, 0.0)
PIPE_MID_BEND_MM = (55.0 - 55.0 / math.sqrt(2.0), 55.0 - 55.0 / math.sqrt(2.0), 0.0)
"""The centreline half-way round the bend."""
PIPE_CONVEX = (-1.0 / math.sqrt(2.0), -1.0 / math.sqrt(2.0), 0.0)
"""At mid-bend, the direction from the centre of curvature out to the convex side."""
PIPE_CONCAVE = (-PIPE_CONVEX[0], -PIPE_CONVEX[1], 0.0)
PIPE_ALONG = (-1.0 / math.sqrt(2.0), 1.0 / math.sqrt(2.0), 0.0)
"""At mid-bend, along the pipe (towards socket B)."""

PIPE_ALONG_BEND = Variants(
    orbit_centre_mm=PIPE_BEND_CENTRE_MM,
    orbits_deg=(-45.0, -30.0, -15.0, 0.0, 15.0, 30.0, 45.0),
)

PIPE_TYPES = (
    GraspType(
        "bend_pair_convex",
        "from above across the bend, fingers 1 and 2 on the convex (outer) side, finger 3 on "
        "the concave side",
        with_mirror(
            Placement(0, PIPE_MID_BEND_MM, 60.0, PIPE_CONVEX, slide_axis=PIPE_CONVEX), 1, axis=2
        ),
        replace(PIPE_ALONG_BEND, slides_mm=(-10.0, 0.0, 10.0), depths_mm=(5.0, -5.0)),
    ),
    GraspType(
        "bend_pair_concave",
        "from above across the bend, fingers 1 and 2 on the concave (inner) side, finger 3 "
        "on the convex side",
        with_mirror(
            Placement(0, PIPE_MID_BEND_MM, 65.0, PIPE_CONCAVE, slide_axis=PIPE_CONVEX), 1, axis=2
        ),
        replace(
            PIPE_ALONG_BEND,
            slides_mm=(-20.0, -10.0),
            turns_deg=(-15.0, 15.0),
            depths_mm=(10.0, 0.0, -10.0),
        ),
    ),
    GraspType(
        "collar",
        "from above across a socket collar (50 mm), finger 3 on one side of it, fingers 1 "
        "and 2 on the other",
        (
            *with_mirror(Placement(0, (70.0, 0.0, 0.0), 60.0, MINUS_Y, slide_axis=X), 1, axis=2),
            *with_mirror(Placement(0, (70.0, 0.0, 0.0), 60.0, Y, slide_axis=X), 1, axis=2),
            *with_mirror(Placement(0, (0.0, 70.0, 0.0), 60.0, MINUS_X, slide_axis=Y), 1, axis=2),
            *with_mirror(Placement(0, (0.0, 70.0, 0.0), 60.0, X, slide_axis=Y), 1, axis=2),
        ),
        Variants(
            slides_mm=(-10.0, 0.0, 10.0), turns_deg=(-10.0, 0.0, 10.0), depths_mm=(5.0, -5.0)
        ),
    ),
    GraspType(
        "bend_along",
        "from above along the bend, spread pi/2 or pi/4: fingers 1 and 2 straddle the pipe, "
        "finger 3 further along it",
        (
            *with_mirror(
                Placement(0, PIPE_MID_BEND_MM, 70.0, PIPE_ALONG, slide_axis=PIPE_CONVEX),
                1,
                axis=2,
            ),
            *with_mirror(
                Placement(
                    0, PIPE_MID_BEND_MM, 70.0, (-PIPE_ALONG[0], -PIPE_ALONG[1], 0.0),
                    slide_axis=PIPE_CONVEX,
                ),
                1,
                axis=2,
            ),
        ),
        replace(
            PIPE_ALONG_BEND,
            spreads=("pi/4", "pi/2"),
            slides_mm=(10.0, 20.0),
            turns_deg=(-10.0, 0.0, 10.0),
        ),
    ),
)


# -------------------------------------------------------------------------------- tables

GRASP_TYPES: dict[str, tuple[GraspType, ...]] = {
    "bent_pipe": PIPE_TYPES,
    "cinder_block": BLOCK_TYPES,
    "pulley": PULLEY_TYPES,
}
"""The operator's grasp types, per bundled object."""


@dataclass(frozen=True)
class Candidate:
    """One variant of one grasp type in one stable pose."""

    grasp_type: str
    stable_pose: int
    grasp: Grasp
    variant: tuple[float, float, float, float, float, str]
    """(orbit deg, slide mm, turn deg, tilt deg, depth mm, spread name): what makes it this
    variant of its placement."""


def hand_rotation(approach: FloatArray, finger_axis: FloatArray, turn_rad: float) -> FloatArray:
    """F_grip's axes in F_obj (columns x, y, z): z the approach, x the finger axis made
    orthogonal to it, then turned by `turn_rad` about z."""
    z = approach / np.linalg.norm(approach)
    x = finger_axis - float(finger_axis @ z) * z
    norm = float(np.linalg.norm(x))
    if norm < 1e-6:
        raise ValueError("finger_axis is parallel to the approach")
    x = x / norm
    y = np.cross(z, x)
    c, s = math.cos(turn_rad), math.sin(turn_rad)
    return np.column_stack([c * x + s * y, -s * x + c * y, z])


def _rotate_about(axis: FloatArray, angle_rad: float) -> FloatArray:
    return quat.to_matrix(quat.from_axis_angle(axis, angle_rad))


def expand(obj: ObjectModel, grasp_type: GraspType) -> list[Candidate]:
    """Every variant of `grasp_type` in every stable pose it is placed in."""
    out: list[Candidate] = []
    v = grasp_type.variants
    orbit_axis = np.asarray(v.orbit_axis, dtype=np.float64)
    orbit_centre = np.asarray(v.orbit_centre_mm, dtype=np.float64) * MM
    for placement in grasp_type.placements:
        pose = obj.stable_pose(placement.stable_pose)
        centre = np.asarray(placement.centre_mm, dtype=np.float64) * MM
        finger = np.asarray(placement.finger_axis, dtype=np.float64)
        slide = np.asarray(placement.slide_axis, dtype=np.float64)
        if np.linalg.norm(slide) > 0:
            slide = slide / np.linalg.norm(slide)
        down = isinstance(placement.approach, str)
        if down and placement.approach != "down":
            raise ValueError(f"unknown approach {placement.approach!r} (use 'down')")
        approach0 = (
            -pose.plane_array()[:3] if down else np.asarray(placement.approach, np.float64)
        )
        for orbit, slide_mm, turn, tilt, depth, spread in itertools.product(
            v.orbits_deg, v.slides_mm, v.turns_deg, v.tilts_deg, v.depths_mm, v.spreads
        ):
            carry = _rotate_about(orbit_axis, math.radians(orbit))
            aim = orbit_centre + carry @ (centre + slide_mm * MM * slide - orbit_centre)
            approach = approach0 if down else carry @ approach0
            rotation = hand_rotation(approach, carry @ finger, math.radians(turn))
            rotation = rotation @ _rotate_about(np.array([0.0, 1.0, 0.0]), math.radians(tilt))
            z = rotation[:, 2]
            position = aim - (placement.standoff_mm - depth) * MM * z
            grasp = Grasp.from_pose(position, quat.from_matrix(rotation), SPREAD[spread])
            out.append(
                Candidate(
                    grasp_type.name,
                    placement.stable_pose,
                    grasp,
                    (orbit, slide_mm, turn, tilt, depth, spread),
                )
            )
    return out


@dataclass(frozen=True)
class ExpertSet:
    """The outcome of one object's generation."""

    primitives: PrimitiveSet
    candidates: int
    trials: int
    """Candidates that cleared the table check and ran in the trial."""
    successes: int
    per_group: dict[tuple[int, str], tuple[int, int, int, int, int]]
    """(stable pose, grasp type) -> (candidates, trials, successes, robust, kept)."""
    wall_seconds: float
    robust: int = 0
    """Successes whose robustness reached `MIN_ROBUSTNESS`."""


_robustness_runner = None


def _init_robustness_worker(obj: ObjectModel) -> None:
    from sim_worker.trial import TrialRunner

    global _robustness_runner
    _robustness_runner = TrialRunner(obj)


def _robustness_of(item: tuple[int, Grasp, int]) -> float:
    from sim_worker.quality import robustness_with

    if _robustness_runner is None:
        raise RuntimeError("robustness worker process was not initialised")
    return robustness_with(_robustness_runner, item[0], item[1], k=item[2])


def robustness_scores(
    obj: ObjectModel,
    items: Sequence[tuple[int, Grasp]],
    k: int = ROBUSTNESS_TRIALS,
    processes: int = 2,
    progress: bool = True,
) -> list[float]:
    """`sim_worker.quality` robustness (share of `k` perturbed trials that succeed) of each
    `(stable pose, grasp)`, in order, over `processes` spawned worker processes."""
    from concurrent.futures import ProcessPoolExecutor
    from multiprocessing import get_context

    from tqdm import tqdm

    work = [(pose, grasp, k) for pose, grasp in items]
    if processes <= 1 or len(work) <= 1:
        _init_robustness_worker(obj)
        serial = tqdm(work, desc=f"robustness {obj.name}", disable=not progress)
        return [_robustness_of(item) for item in serial]
    with ProcessPoolExecutor(
        max_workers=processes,
        mp_context=get_context("spawn"),
        initializer=_init_robustness_worker,
        initargs=(obj,),
    ) as pool:
        results = pool.map(_robustness_of, work, chunksize=max(1, len(work) // (processes * 8)))
        bar = tqdm(results, total=len(work), desc=f"robustness {obj.name}", disable=not progress)
        return list(bar)


def build_expert_set(
    obj: ObjectModel,
    grasp_types: Sequence[GraspType],
    *,
    target: int = TARGET_ROWS,
    processes: int = 2,
    progress: bool = True,
    robustness_trials: int = ROBUSTNESS_TRIALS,
    min_robustness: float = MIN_ROBUSTNESS,
) -> ExpertSet:
    """Run every variant of every grasp type, keep the successes that are robust (at least
    `min_robustness` of `robustness_trials` perturbed trials succeed; 0 trials keeps every
    success), pick `target` spread out over the groups, and return them as primitives (rows
    ordered by pose, type, variant)."""
    from sim_worker.seed import allocate, diverse_subset
    from sim_worker.trial import run_trials

    started = time.perf_counter()
    candidates = [c for t in grasp_types for c in expand(obj, t)]
    # An operator does not try a grasp whose open hand is through the table.
    planes = {p.index: p.plane_array() for p in obj.stable_poses}
    clear = clears_table(
        np.asarray([c.grasp.as_vector() for c in candidates]).reshape(-1, 8),
        np.asarray([planes[c.stable_pose] for c in candidates]).reshape(-1, 4),
    )
    tried_list = [c for c, ok in zip(candidates, clear, strict=True) if ok]
    outcomes = run_trials(
        obj, [(c.stable_pose, c.grasp) for c in tried_list], processes=processes, progress=progress
    )
    winners = [c for c, o in zip(tried_list, outcomes, strict=True) if o.success]
    if robustness_trials > 0:
        scores = robustness_scores(
            obj,
            [(c.stable_pose, c.grasp) for c in winners],
            k=robustness_trials,
            processes=processes,
            progress=progress,
        )
    else:
        scores = [1.0] * len(winners)
    successes: dict[tuple[int, str], list[tuple[float, int, Candidate]]] = {}
    for i, (c, score) in enumerate(zip(winners, scores, strict=True)):
        successes.setdefault((c.stable_pose, c.grasp_type), []).append((score, i, c))
    groups: dict[tuple[int, str], list[Candidate]] = {}
    robust_count: Counter[tuple[int, str]] = Counter()
    for key, scored in successes.items():
        robust = [c for score, _, c in scored if score >= min_robustness]
        robust_count[key] = len(robust)
        if len(robust) < MIN_GROUP_ROWS:
            ranked = sorted(scored, key=lambda t: (-t[0], t[1]))[:MIN_GROUP_ROWS]
            robust = [c for _, _, c in sorted(ranked, key=lambda t: t[1])]  # trial order
        groups[key] = robust
    tried = Counter((c.stable_pose, c.grasp_type) for c in candidates)
    run = Counter((c.stable_pose, c.grasp_type) for c in tried_list)
    quota = allocate({k: len(v) for k, v in groups.items()}, target)
    chosen: list[Candidate] = []
    for key in sorted(groups):
        members = groups[key]
        picked = diverse_subset(
            np.asarray([c.grasp.as_vector() for c in members]), quota[key]
        )
        chosen.extend(members[i] for i in sorted(picked))
    order: dict[str, int] = {}
    for t in grasp_types:
        order.setdefault(t.name, len(order))
    chosen.sort(key=lambda c: (c.stable_pose, order[c.grasp_type]))
    rows = np.asarray(
        [np.concatenate([c.grasp.as_vector(), planes[c.stable_pose]]) for c in chosen]
    ).reshape(-1, 12)
    primitives = primitives_from_arrays(
        rows, [c.stable_pose for c in chosen], [c.grasp_type for c in chosen],
        source=f"{obj.name}.csv",
    )
    kept = Counter((c.stable_pose, c.grasp_type) for c in chosen)
    per_group = {
        key: (
            tried[key], run[key], len(successes.get(key, [])), robust_count[key], kept[key]
        )
        for key in sorted(tried)
    }
    return ExpertSet(
        primitives=primitives,
        candidates=len(candidates),
        trials=len(tried_list),
        successes=len(winners),
        per_group=per_group,
        wall_seconds=time.perf_counter() - started,
        robust=sum(robust_count.values()),
    )


def requirement_problems(obj: ObjectModel, primitives: PrimitiveSet) -> list[str]:
    """What an expert set lacks against the requirements (empty when it meets them all)."""
    problems = []
    poses = {p.index for p in obj.stable_poses}
    missing = sorted(poses - set(primitives.stable_poses.tolist()))
    if missing:
        problems.append(f"stable poses without primitives: {missing}")
    types = set(primitives.grasp_types)
    if len(types) < MIN_GRASP_TYPES:
        problems.append(f"{len(types)} grasp types, need {MIN_GRASP_TYPES}")
    spreads = {
        name for name, value in SPREAD.items()
        if np.any(np.abs(primitives.grasps[:, 7] - value) < 1e-6)
    }
    if len(spreads) < MIN_SPREAD_VALUES:
        problems.append(f"spread values used: {sorted(spreads)}, need {MIN_SPREAD_VALUES}")
    low, high = ROWS_RANGE
    if not low <= len(primitives) <= high:
        problems.append(f"{len(primitives)} rows, need {low}-{high}")
    return problems


def main(argv: Sequence[str] | None = None) -> int:
    parser = OneLineParser(
        prog="assets/primitives.py",
        description="Generate the expert primitive sets assets/primitives/<object>.csv: every "
        "variant of each object's named grasp types runs in the trial; successes are kept."
    )
    parser.add_argument(
        "--object", action="append", choices=sorted(GRASP_TYPES), metavar="NAME",
        help=f"object to build (repeatable; default all: {', '.join(sorted(GRASP_TYPES))})",
    )
    parser.add_argument("--processes", type=int, default=2, help="trial processes (default 2)")
    parser.add_argument(
        "--target", type=int, default=TARGET_ROWS, help=f"rows per object (default {TARGET_ROWS})"
    )
    parser.add_argument(
        "--robustness-trials", type=int, default=ROBUSTNESS_TRIALS, metavar="K",
        help=f"perturbed trials per success (default {ROBUSTNESS_TRIALS}; 0 keeps every success)",
    )
    parser.add_argument(
        "--min-robustness", type=float, default=MIN_ROBUSTNESS, metavar="Q",
        help=f"share of them that must succeed (default {MIN_ROBUSTNESS})",
    )
    parser.add_argument(
        "--out-dir", type=Path, default=PRIMITIVES_DIR,
        help="where the CSVs go (default %(default)s)",
    )
    args = parser.parse_args(argv)
    if args.processes < 1:
        parser.error("--processes must be at least 1")
    if args.target < 1:
        parser.error("--target must be at least 1")
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    from grasp.objects import load_asset
    from grasp.primitives import write_primitives

    args.out_dir.mkdir(parents=True, exist_ok=True)
    failed = False
    for name in args.object or sorted(GRASP_TYPES):
        obj = load_asset(name)
        result = build_expert_set(
            obj,
            GRASP_TYPES[name],
            target=args.target,
            processes=args.processes,
            robustness_trials=args.robustness_trials,
            min_robustness=args.min_robustness,
        )
        path = args.out_dir / f"{name}.csv"
        write_primitives(path, replace(result.primitives, source=path.name))
        print(
            f"{name}: {result.candidates} candidates, {result.trials} clear of the table and "
            f"run, {result.successes} succeeded, {result.robust} robust, "
            f"{len(result.primitives)} kept -> {path} ({result.wall_seconds:.0f} s)"
        )
        for (pose, kind), (made, ran, won, robust, kept) in result.per_group.items():
            print(
                f"  pose {pose} {kind:<20} {made:4d} candidates {ran:4d} run "
                f"{won:4d} succeeded {robust:4d} robust {kept:4d} kept"
            )
        problems = requirement_problems(obj, result.primitives)
        for problem in problems:
            print(f"  NOT MET: {problem}")
        failed = failed or bool(problems)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
