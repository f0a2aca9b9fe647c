"""The three-fingered underactuated gripper as MJCF, built from the dimensions in `grasp.gripper`.

Structure (design.md section 4), all in F_grip (the hand body's frame is F_grip itself):

- `hand_mocap` (mocap body) welded to `hand` (free body): the palm, a cylinder whose front
  surface is the plane z = -GRIP_FRAME_OFFSET_M, and the site `grip` at the F_grip origin.
- Per finger: `f<i>_knuckle` (in the palm plane, its top face flush with the palm surface;
  fingers 1 and 2 turn on a spread hinge about the palm normal at (0, +/-Aw), finger 3 is
  fixed), `f<i>_proximal` on the proximal hinge at the end of the knuckle, `f<i>_distal` on
  the distal hinge at the end of the proximal link. Open = links straight along +z; a
  positive proximal/distal angle curls the link towards the palm axis.
- One position actuator per finger (`f<i>_close`) on a fixed tendon `q_proximal + q_distal`.
  The distal joint is pressed against its lower limit by a preloaded spring, so it stays
  straight until the tendon force exceeds DISTAL_BREAKAWAY_TORQUE_NM, which happens only when
  the proximal link is blocked: the underactuated "TorqueSwitch" behaviour.
- The real hand drives each proximal joint through a worm gear, which is not backdrivable.
  The trial models it in two parts: while closing, the proximal joint's lower limit follows
  its angle (a ratchet: the link advances but contact cannot push it back open); once the
  finger stalls, `f<i>_lock`, a joint equality on the proximal joint that is inactive in the
  model, is activated at the stalled angle, so a closed finger does not open under load.
- `spread`: one position actuator on finger 1's spread joint; `spread_coupling` makes
  finger 2's spread joint equal to it. Both spread joints turn by +theta about their own axis;
  finger 2's axis is -z, so it turns by -theta about the palm normal as `finger_bases` says.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np
from numpy.typing import NDArray

from grasp import gripper as dims

# --- Masses. Total from [BH-DS] (0.98 kg); the split is an estimate: a solid aluminium link of
# 70 x 24 x 18 mm weighs 82 g (2700 kg/m^3), the real links are pocketed shells with pads.
KNUCKLE_MASS_KG = 0.050
PROXIMAL_MASS_KG = 0.065
DISTAL_MASS_KG = 0.035
PALM_MASS_KG = dims.HAND_MASS_KG - 3 * (KNUCKLE_MASS_KG + PROXIMAL_MASS_KG + DISTAL_MASS_KG)

PAD_THICKNESS_M = 0.004
"""Rubber pad on the inner face of each link; part of FINGER_THICKNESS_M ("pad included")."""

PAD_FRICTION = 0.9
"""Rubber pad sliding friction: 0.8-1.0 on metal, concrete and PVC (Engineering ToolBox,
"Friction and Friction Coefficients", rubber rows). Used only where the pad meets something
other than the object (table, other fingers): object geoms carry a higher contact priority
and bring their own per-pair value, see `sim_worker.scene`."""

SHELL_FRICTION = 0.4
"""Aluminium link shells and palm: aluminium on steel/concrete ~0.4 (Engineering ToolBox)."""

TORSIONAL_FRICTION_M = 0.005
"""Torsional friction length for condim 4 (MuJoCo's default), about a pad contact patch."""

ROLLING_FRICTION_M = 0.0001
"""Rolling friction length (MuJoCo's default); pads use condim 4, so it is unused there."""

FINGER_ARMATURE_KG_M2 = 0.002
"""Reflected rotor inertia at the finger joints: a ~1e-7 kg m^2 motor through the BH's ~125:1
worm reduction gives 1.6e-3 kg m^2. It also keeps the light links well conditioned."""

SPREAD_ARMATURE_KG_M2 = 0.005
FINGER_DAMPING_NMS_RAD = 0.01
"""Viscous friction of the finger joints; small so that a free finger's tendon load stays
well under the distal breakaway torque while it closes."""

SPREAD_DAMPING_NMS_RAD = 0.5

DISTAL_SPRING_STIFFNESS_NM_RAD = 0.2
"""The distal return spring. Its reference is put beyond the lower limit so that, at the
limit, it pushes with exactly DISTAL_BREAKAWAY_TORQUE_NM (the preload); soft, so the
preload grows only to 0.52 N m over the 48 deg of curl (a long-wound torsion spring)."""

TENDON_TRAVEL_RAD = dims.PROXIMAL_RANGE_RAD[1] + dims.DISTAL_RANGE_RAD[1]
"""Tendon length q_proximal + q_distal of a fully closed finger: the close command's end."""

TENDON_FORCE_LIMIT_NM = (
    dims.DISTAL_BREAKAWAY_TORQUE_NM + dims.FINGERTIP_FORCE_N * dims.DISTAL_LENGTH_M
)
"""Actuator force limit (1.35 N m). The tendon's moment arm is 1 on both joints; in the usual
closed state (proximal blocked and held, distal curled onto the object) the distal joint gets
this torque less the spring's, so the distal tip presses with FINGERTIP_FORCE_N ([BH-DS]
20 N) at breakaway and about 17 N fully curled. A straight finger pushing with its tip through
the proximal joint gives 1.35 / 0.12 m = 11 N."""

CLOSE_KP_NM_RAD = 10.0
"""Tendon servo stiffness: the force reaches the breakaway torque 35 mrad after the
proximal link is blocked, and the force limit 0.135 rad after, i.e. within ~0.05 s of the
ramped command."""

CLOSE_KV_NMS_RAD = 0.25
"""Tendon servo damping, about critical for the finger's inertia. Damping in the servo (not
in the joint) leaves the steady force of a freely closing finger small."""

SPREAD_KP_NM_RAD = 40.0
SPREAD_FORCE_LIMIT_NM = 5.0

WELD_SOLREF = (0.03, 1.0)
"""Hand-to-mocap weld time constant (s) and damping ratio. It stands for the arm's finite
stiffness and filters the 125 Hz staircase of mocap targets: under a 1.5 kg payload the hand
sags about 5 mm, which the trial measures against (slip is relative to the palm)."""

LOCK_SOLREF = (0.004, 1.0)
"""Stalled-finger lock: the stiffest stable time constant at a 2 ms step (2 x timestep)."""

PROXIMAL_LIMIT_SOLREF = (0.004, 1.0)
"""The proximal joint's lower limit doubles as the worm gear's ratchet while closing (the
trial moves it up to the current angle), so it is as stiff as the lock."""

COUPLING_SOLREF = (0.004, 1.0)

CONTACT_SOLREF = (0.004, 1.0)
"""Every contact of the scene (hand, object, table): the stiffest stable time constant at the
2 ms step, as for the lock (MuJoCo's guidance: timeconst at least 2 x timestep; documentation,
"Modeling: Solver parameters"). The parts are rigid at the scale the trial looks at:
aluminium, concrete and PVC deflect by micrometres under the hand's 20 N, and a 4 mm rubber
pad (Shore A 60, E about 4 MPa) by about 0.2 mm over a 1 cm^2 patch. MuJoCo's default, 0.02 s,
let a finger sink up to 18 mm into the cinder block, because the contact then took about a
third of any push of the hand's mocap weld (0.03 s) against a part that does not move."""

FINGER_RGBA = "0.55 0.57 0.6 1"
PAD_RGBA = "0.12 0.12 0.12 1"
PALM_RGBA = "0.35 0.37 0.4 1"

HAND_BODY = "hand"
HAND_MOCAP_BODY = "hand_mocap"
HAND_JOINT = "hand_free"
GRIP_SITE = "grip"
PALM_GEOM = "palm"
SPREAD_ACTUATOR = "spread"
HAND_WELD = "hand_weld"
SPREAD_COUPLING = "spread_coupling"
SPREADING_FINGERS = (1, 2)


def finger_body(finger: int, link: str) -> str:
    return f"f{finger}_{link}"


def proximal_joint(finger: int) -> str:
    return f"f{finger}_proximal"


def distal_joint(finger: int) -> str:
    return f"f{finger}_distal"


def spread_joint(finger: int) -> str:
    return f"f{finger}_spread"


def close_actuator(finger: int) -> str:
    return f"f{finger}_close"


def finger_tendon(finger: int) -> str:
    return f"f{finger}_tendon"


def lock_equality(finger: int) -> str:
    return f"f{finger}_lock"


def _v(*values: float) -> str:
    return " ".join(f"{v:.9g}" for v in values)


@dataclass(frozen=True)
class GripperMjcf:
    """MJCF fragments of the gripper, to be placed in the matching sections of a scene."""

    default: str
    worldbody: str
    tendon: str
    actuator: str
    equality: str
    contact: str


def _link_geoms(finger: int, link: str, length_m: float, mass_kg: float) -> str:
    """Shell and pad boxes of one link, in the link body frame (joint at the origin, link
    along +z, closing towards -x, the inner face at x = -FINGER_THICKNESS_M / 2)."""
    half_w = dims.FINGER_WIDTH_M / 2
    inner = -dims.FINGER_THICKNESS_M / 2
    shell_half = (dims.FINGER_THICKNESS_M - PAD_THICKNESS_M) / 2
    shell_x = inner + PAD_THICKNESS_M + shell_half
    pad_x = inner + PAD_THICKNESS_M / 2
    z = length_m / 2
    name = finger_body(finger, link)
    return (
        f'<geom name="{name}_link" class="shell" pos="{_v(shell_x, 0, z)}" '
        f'size="{_v(shell_half, half_w, z)}" mass="{mass_kg:.9g}"/>\n'
        f'<geom name="{name}_pad" class="pad" pos="{_v(pad_x, 0, z)}" '
        f'size="{_v(PAD_THICKNESS_M / 2, half_w, z)}"/>\n'
    )


def _finger(finger: int) -> str:
    """Knuckle, proximal and distal bodies of one finger, children of the hand body."""
    z_palm = -dims.GRIP_FRAME_OFFSET_M
    if finger == dims.FIXED_FINGER:
        # The fixed finger's knuckle frame points its x axis along -x of F_grip (out of the
        # hand), so the same link code closes it towards +x.
        pos = (0.0, 0.0, z_palm)
        quat = "0 0 0 1"
        spread = ""
    else:
        side = 1.0 if finger == 1 else -1.0
        pos = (0.0, side * dims.SPREAD_AXIS_OFFSET_M, z_palm)
        quat = "1 0 0 0"
        spread = (
            f'<joint name="{spread_joint(finger)}" class="spread" axis="0 0 {side:g}"/>\n'
        )
    half_t = dims.FINGER_THICKNESS_M / 2
    knuckle = (
        f'<geom name="{finger_body(finger, "knuckle")}" class="shell" '
        f'pos="{_v(dims.KNUCKLE_LENGTH_M / 2, 0, -half_t)}" '
        f'size="{_v(dims.KNUCKLE_LENGTH_M / 2, dims.FINGER_WIDTH_M / 2, half_t)}" '
        f'mass="{KNUCKLE_MASS_KG:.9g}"/>\n'
    )
    return (
        f'<body name="{finger_body(finger, "knuckle")}" pos="{_v(*pos)}" quat="{quat}">\n'
        f"{spread}{knuckle}"
        f'<body name="{finger_body(finger, "proximal")}" pos="{_v(dims.KNUCKLE_LENGTH_M, 0, 0)}">\n'
        f'<joint name="{proximal_joint(finger)}" class="proximal"/>\n'
        f"{_link_geoms(finger, 'proximal', dims.PROXIMAL_LENGTH_M, PROXIMAL_MASS_KG)}"
        f'<body name="{finger_body(finger, "distal")}" pos="{_v(0, 0, dims.PROXIMAL_LENGTH_M)}">\n'
        f'<joint name="{distal_joint(finger)}" class="distal"/>\n'
        f"{_link_geoms(finger, 'distal', dims.DISTAL_LENGTH_M, DISTAL_MASS_KG)}"
        f'<site name="f{finger}_tip" pos="{_v(-half_t, 0, dims.DISTAL_LENGTH_M)}" '
        'size="0.002"/>\n'
        "</body>\n</body>\n</body>\n"
    )


def gripper_mjcf() -> GripperMjcf:
    """The gripper's MJCF fragments (defaults, bodies, tendons, actuators, equalities, contact
    exclusions). Every dimension comes from `grasp.gripper`."""
    prox_lo, prox_hi = dims.PROXIMAL_RANGE_RAD
    dist_lo, dist_hi = dims.DISTAL_RANGE_RAD
    spread_lo, spread_hi = dims.SPREAD_RANGE_RAD
    spring_ref = dist_lo - dims.DISTAL_BREAKAWAY_TORQUE_NM / DISTAL_SPRING_STIFFNESS_NM_RAD
    friction = f"{{}} {TORSIONAL_FRICTION_M:g} {ROLLING_FRICTION_M:g}"
    default = (
        '<default class="gripper">\n'
        f'<geom friction="{friction.format(f"{SHELL_FRICTION:g}")}" '
        f'solref="{_v(*CONTACT_SOLREF)}" rgba="{FINGER_RGBA}"/>\n'
        f'<default class="shell"><geom type="box" condim="3"/></default>\n'
        f'<default class="pad"><geom type="box" condim="4" density="0" '
        f'friction="{friction.format(f"{PAD_FRICTION:g}")}" rgba="{PAD_RGBA}"/></default>\n'
        '<default class="proximal"><joint type="hinge" axis="0 -1 0" limited="true" '
        f'range="{_v(prox_lo, prox_hi)}" armature="{FINGER_ARMATURE_KG_M2:g}" '
        f'damping="{FINGER_DAMPING_NMS_RAD:g}" '
        f'solreflimit="{_v(*PROXIMAL_LIMIT_SOLREF)}"/></default>\n'
        '<default class="distal"><joint type="hinge" axis="0 -1 0" limited="true" '
        f'range="{_v(dist_lo, dist_hi)}" armature="{FINGER_ARMATURE_KG_M2:g}" '
        f'damping="{FINGER_DAMPING_NMS_RAD:g}" '
        f'stiffness="{DISTAL_SPRING_STIFFNESS_NM_RAD:g}" springref="{spring_ref:.9g}"/>'
        "</default>\n"
        '<default class="spread"><joint type="hinge" limited="true" '
        f'range="{_v(spread_lo, spread_hi)}" armature="{SPREAD_ARMATURE_KG_M2:g}" '
        f'damping="{SPREAD_DAMPING_NMS_RAD:g}"/></default>\n'
        "</default>\n"
    )
    palm_half_depth = dims.PALM_DEPTH_M / 2
    fingers = "".join(_finger(f) for f in dims.FINGER_IDS)
    worldbody = (
        f'<body name="{HAND_MOCAP_BODY}" mocap="true"/>\n'
        f'<body name="{HAND_BODY}" childclass="gripper" gravcomp="1">\n'
        f'<freejoint name="{HAND_JOINT}"/>\n'
        f'<geom name="{PALM_GEOM}" type="cylinder" class="shell" rgba="{PALM_RGBA}" '
        f'pos="{_v(0, 0, -dims.GRIP_FRAME_OFFSET_M - palm_half_depth)}" '
        f'size="{_v(dims.PALM_RADIUS_M, palm_half_depth)}" mass="{PALM_MASS_KG:.9g}"/>\n'
        f'<site name="{GRIP_SITE}" size="0.004" rgba="1 0.2 0.2 1"/>\n'
        f"{fingers}</body>\n"
    )
    tendon = "".join(
        f'<fixed name="{finger_tendon(f)}"><joint joint="{proximal_joint(f)}" coef="1"/>'
        f'<joint joint="{distal_joint(f)}" coef="1"/></fixed>\n'
        for f in dims.FINGER_IDS
    )
    actuator = "".join(
        f'<position name="{close_actuator(f)}" tendon="{finger_tendon(f)}" '
        f'kp="{CLOSE_KP_NM_RAD:g}" kv="{CLOSE_KV_NMS_RAD:g}" ctrlrange="0 {TENDON_TRAVEL_RAD:.9g}" '
        f'forcelimited="true" forcerange="{_v(-TENDON_FORCE_LIMIT_NM, TENDON_FORCE_LIMIT_NM)}"/>\n'
        for f in dims.FINGER_IDS
    ) + (
        f'<position name="{SPREAD_ACTUATOR}" joint="{spread_joint(1)}" kp="{SPREAD_KP_NM_RAD:g}" '
        f'ctrlrange="{_v(spread_lo, spread_hi)}" forcelimited="true" '
        f'forcerange="{_v(-SPREAD_FORCE_LIMIT_NM, SPREAD_FORCE_LIMIT_NM)}"/>\n'
    )
    equality = (
        f'<weld name="{HAND_WELD}" body1="{HAND_MOCAP_BODY}" body2="{HAND_BODY}" '
        f'solref="{_v(*WELD_SOLREF)}"/>\n'
        f'<joint name="{SPREAD_COUPLING}" joint1="{spread_joint(2)}" joint2="{spread_joint(1)}" '
        f'polycoef="0 1 0 0 0" solref="{_v(*COUPLING_SOLREF)}"/>\n'
    ) + "".join(
        f'<joint name="{lock_equality(f)}" joint1="{proximal_joint(f)}" polycoef="0 0 0 0 0" '
        f'active="false" solref="{_v(*LOCK_SOLREF)}"/>\n'
        for f in dims.FINGER_IDS
    )
    pairs: list[tuple[str, str]] = []
    for f in dims.FINGER_IDS:
        knuckle, proximal, distal = (finger_body(f, k) for k in ("knuckle", "proximal", "distal"))
        # The model puts the proximal hinge on the palm plane (grasp.gripper); past 90 deg of
        # closing the links sweep through where the real hand has its finger wells, so the
        # palm and knuckles never collide with their own finger chains.
        pairs += [(HAND_BODY, knuckle), (HAND_BODY, proximal), (knuckle, proximal)]
        pairs += [(HAND_BODY, distal), (knuckle, distal)]
    knuckles = [finger_body(f, "knuckle") for f in dims.FINGER_IDS]
    pairs += [(a, b) for i, a in enumerate(knuckles) for b in knuckles[i + 1 :]]
    contact = "".join(f'<exclude body1="{a}" body2="{b}"/>\n' for a, b in pairs)
    return GripperMjcf(default, worldbody, tendon, actuator, equality, contact)


IntArray = NDArray[np.int64]


@dataclass(frozen=True)
class GripperIndex:
    """Ids and addresses of the gripper's parts in a compiled model (fingers in FINGER_IDS
    order), so the trial loop works on arrays, not names."""

    hand_body: int
    mocap: int
    hand_qpos: int
    hand_dof: int
    grip_site: int
    proximal_joints: IntArray
    proximal_qpos: IntArray
    proximal_dof: IntArray
    distal_qpos: IntArray
    distal_dof: IntArray
    spread_qpos: IntArray
    close_actuators: IntArray
    spread_actuator: int
    locks: IntArray
    hand_geoms: IntArray
    finger_geoms: tuple[IntArray, ...]
    """Geoms of each finger's proximal and distal links (shells and pads)."""

    @classmethod
    def of(cls, model: mujoco.MjModel) -> GripperIndex:
        def oid(kind: mujoco.mjtObj, name: str) -> int:
            i = int(mujoco.mj_name2id(model, kind, name))
            if i < 0:
                raise KeyError(f"the model has no {kind.name} named {name!r}")
            return i

        body, joint = mujoco.mjtObj.mjOBJ_BODY, mujoco.mjtObj.mjOBJ_JOINT
        act, eq = mujoco.mjtObj.mjOBJ_ACTUATOR, mujoco.mjtObj.mjOBJ_EQUALITY

        def joints(names: list[str]) -> tuple[IntArray, IntArray]:
            ids = [oid(joint, n) for n in names]
            return (
                np.array([model.jnt_qposadr[i] for i in ids], dtype=np.int64),
                np.array([model.jnt_dofadr[i] for i in ids], dtype=np.int64),
            )

        fingers = dims.FINGER_IDS
        prox_ids = np.array([oid(joint, proximal_joint(f)) for f in fingers], dtype=np.int64)
        prox_q, prox_d = joints([proximal_joint(f) for f in fingers])
        dist_q, dist_d = joints([distal_joint(f) for f in fingers])
        spread_q, _ = joints([spread_joint(f) for f in SPREADING_FINGERS])
        hand = oid(body, HAND_BODY)
        hand_joint = oid(joint, HAND_JOINT)
        hand_bodies = {hand} | {
            oid(body, finger_body(f, k))
            for f in fingers
            for k in ("knuckle", "proximal", "distal")
        }
        geom_body = np.asarray(model.geom_bodyid)
        hand_geoms = np.flatnonzero(np.isin(geom_body, sorted(hand_bodies)))
        finger_geoms = tuple(
            np.flatnonzero(
                np.isin(
                    geom_body,
                    [oid(body, finger_body(f, "proximal")), oid(body, finger_body(f, "distal"))],
                )
            )
            for f in fingers
        )
        return cls(
            hand_body=hand,
            mocap=int(model.body_mocapid[oid(body, HAND_MOCAP_BODY)]),
            hand_qpos=int(model.jnt_qposadr[hand_joint]),
            hand_dof=int(model.jnt_dofadr[hand_joint]),
            grip_site=oid(mujoco.mjtObj.mjOBJ_SITE, GRIP_SITE),
            proximal_joints=prox_ids,
            proximal_qpos=prox_q,
            proximal_dof=prox_d,
            distal_qpos=dist_q,
            distal_dof=dist_d,
            spread_qpos=spread_q,
            close_actuators=np.array([oid(act, close_actuator(f)) for f in fingers]),
            spread_actuator=oid(act, SPREAD_ACTUATOR),
            locks=np.array([oid(eq, lock_equality(f)) for f in fingers]),
            hand_geoms=hand_geoms.astype(np.int64),
            finger_geoms=tuple(g.astype(np.int64) for g in finger_geoms),
        )

