// The open hand drawn in F_grip (design.md section 3), from the dimensions the service serves
// out of `grasp/gripper.py` (`GET /viewer/gripper.json`), so the page never carries its own
// copy of a number. `fingerBases` is `grasp.gripper.finger_bases`; a browser test compares
// the two.
//
// F_grip: +z the approach, out of the palm; +x from the fixed finger 3 towards fingers 1 and 2;
// the palm surface is the plane z = -grip_frame_offset_m. Open fingers stand straight along +z.

import * as THREE from "three";

import type { GripperDims } from "./api";

export interface FingerBase {
  finger: number;
  position: [number, number, number];
  closing: [number, number, number];
}

export function fingerBases(dims: GripperDims, spreadRad: number): FingerBase[] {
  const z = -dims.grip_frame_offset_m;
  const out: FingerBase[] = [];
  for (const [finger, side] of [[1, 1.0], [2, -1.0]] as const) {
    const angle = side * spreadRad;
    const ox = Math.cos(angle);
    const oy = Math.sin(angle);
    out.push({
      finger,
      position: [
        dims.knuckle_length_m * ox,
        side * dims.spread_axis_offset_m + dims.knuckle_length_m * oy,
        z,
      ],
      closing: [-ox, -oy, 0.0],
    });
  }
  out.push({ finger: 3, position: [-dims.knuckle_length_m, 0.0, z], closing: [1.0, 0.0, 0.0] });
  return out;
}

const PALM_PLATE_M = 0.012;
/** Drawn thickness of the palm disc behind the palm surface (the body behind it is not drawn). */
const JOINT_GAP_M = 0.003;
/** Gap drawn between the proximal and distal links, so the joint reads. */
const KNUCKLE_BAR_M = 0.012;
/** Drawn width of the bar from a spreading finger's axis to its proximal joint. */

/** Shared geometries for every drawn hand (one set per dimension set). */
export class HandGeometry {
  readonly palm: THREE.BufferGeometry;
  readonly proximal: THREE.BufferGeometry;
  readonly distal: THREE.BufferGeometry;
  readonly knuckle: THREE.BufferGeometry;

  constructor(readonly dims: GripperDims) {
    this.palm = new THREE.CylinderGeometry(dims.palm_radius_m, dims.palm_radius_m, PALM_PLATE_M, 40)
      .rotateX(Math.PI / 2)
      .translate(0, 0, -dims.grip_frame_offset_m - PALM_PLATE_M / 2);
    // Links are boxes in a local frame (closing direction, across the finger, +z), with the
    // proximal joint at the local origin.
    this.proximal = new THREE.BoxGeometry(
      dims.finger_thickness_m, dims.finger_width_m, dims.proximal_length_m - JOINT_GAP_M / 2,
    ).translate(0, 0, (dims.proximal_length_m - JOINT_GAP_M / 2) / 2);
    this.distal = new THREE.BoxGeometry(
      dims.finger_thickness_m * 0.9, dims.finger_width_m * 0.9, dims.distal_length_m - JOINT_GAP_M / 2,
    ).translate(0, 0, dims.proximal_length_m + JOINT_GAP_M / 2 + (dims.distal_length_m - JOINT_GAP_M / 2) / 2);
    // Unit-length bar along local +x, scaled per finger.
    this.knuckle = new THREE.BoxGeometry(1, KNUCKLE_BAR_M, KNUCKLE_BAR_M * 0.6).translate(0.5, 0, 0);
  }

  /**
   * The open hand at `spreadRad`, in F_grip: palm disc, fingers 1 and 2 on bars from their spread
   * axes, finger 3 fixed. All parts share `material`.
   */
  build(spreadRad: number, material: THREE.Material): THREE.Group {
    const hand = new THREE.Group();
    const palm = new THREE.Mesh(this.palm, material);
    hand.add(palm);
    const zAxis = new THREE.Vector3(0, 0, 1);
    for (const base of fingerBases(this.dims, spreadRad)) {
      const closing = new THREE.Vector3(...base.closing);
      const across = new THREE.Vector3().crossVectors(zAxis, closing);
      const finger = new THREE.Group();
      finger.matrixAutoUpdate = false;
      finger.matrix.makeBasis(closing, across, zAxis).setPosition(...base.position);
      finger.add(new THREE.Mesh(this.proximal, material), new THREE.Mesh(this.distal, material));
      finger.userData.finger = base.finger;
      hand.add(finger);
      if (base.finger !== 3) {
        // The bar from the spread axis (0, +/-Aw) on the palm plane to the proximal joint.
        const side = base.finger === 1 ? 1 : -1;
        const from = new THREE.Vector3(0, side * this.dims.spread_axis_offset_m, base.position[2]);
        const to = new THREE.Vector3(...base.position);
        const along = to.clone().sub(from);
        const bar = new THREE.Mesh(this.knuckle, material);
        bar.position.copy(from);
        bar.quaternion.setFromUnitVectors(new THREE.Vector3(1, 0, 0), along.clone().normalize());
        bar.scale.set(along.length(), 1, 1);
        hand.add(bar);
      }
    }
    return hand;
  }
}
