// The 3D view: the table (world z = 0, z up, as in the simulator), the object resting on it in
// the chosen stable pose, and the sampled grasps drawn as open hands in the object frame.
//
// The object is placed as `grasp.plane.pose_from_plane` does: the rotation that takes the
// plane's normal (a, b, c) onto world +z, and a lift of d, so that a point p of F_obj on the
// plane (n . p + d = 0) lands on z = 0. Grasps and their approach arrows are children of the
// object frame, since the API gives them in F_obj.
//
// The view renders on demand (a change of camera or content), not in a loop: a headless
// browser on a shared CPU then idles.

import * as THREE from "three";
import { OrbitControls } from "three/examples/jsm/controls/OrbitControls.js";
import { GLTFLoader } from "three/examples/jsm/loaders/GLTFLoader.js";
import { toCreasedNormals } from "three/examples/jsm/utils/BufferGeometryUtils.js";

import type { GripperDims, Vec3, Vec4 } from "./api";
import { HandGeometry } from "./gripper";

export interface DrawnGrasp {
  position: Vec3;
  quaternion: Vec4;
  spread: number;
  pre_grasp_position: Vec3;
}

const BACKGROUND = 0xeef1f5;
const OBJECT_COLOR = 0x9aa3ad;
const TABLE_COLOR = 0xd8d2c4;
const CREASE_ANGLE_RAD = THREE.MathUtils.degToRad(35);
const DIMMED_OPACITY = 0.15;
const CLICK_SLOP_PX = 5;
/** Room left around a lone object for the hands that will come (about a finger and a palm). */
const EMPTY_MARGIN_M = 0.12;

interface HandEntry {
  root: THREE.Group;
  material: THREE.MeshStandardMaterial;
  arrow: THREE.ArrowHelper;
  color: THREE.Color;
}

/** World-from-object rotation and lift that rest the object on its table `plane`. */
export function poseFromPlane(plane: Vec4): { quaternion: THREE.Quaternion; lift: number } {
  const normal = new THREE.Vector3(plane[0], plane[1], plane[2]);
  const norm = normal.length();
  normal.divideScalar(norm);
  return {
    quaternion: new THREE.Quaternion().setFromUnitVectors(normal, new THREE.Vector3(0, 0, 1)),
    lift: plane[3] / norm,
  };
}

export class GraspScene {
  readonly renderer: THREE.WebGLRenderer;
  private readonly scene = new THREE.Scene();
  private readonly camera = new THREE.PerspectiveCamera(40, 1, 0.005, 20);
  private readonly controls: OrbitControls;
  private readonly objectFrame = new THREE.Group();
  private readonly graspLayer = new THREE.Group();
  private readonly hands: HandGeometry;
  private mesh: THREE.Object3D | null = null;
  private entries: HandEntry[] = [];
  private pending = false;
  /** The user has orbited or zoomed: stop re-framing on their behalf. */
  private userMoved = false;
  private frames = 0;
  private pickHandler: (index: number | null) => void = () => {};

  constructor(private readonly container: HTMLElement, dims: GripperDims) {
    this.hands = new HandGeometry(dims);
    this.renderer = new THREE.WebGLRenderer({ antialias: true, preserveDrawingBuffer: true });
    this.renderer.setPixelRatio(Math.min(window.devicePixelRatio, 2));
    this.renderer.setClearColor(BACKGROUND);
    container.appendChild(this.renderer.domElement);

    this.camera.up.set(0, 0, 1);
    this.camera.position.set(0.35, -0.45, 0.3);
    this.controls = new OrbitControls(this.camera, this.renderer.domElement);
    this.controls.addEventListener("change", () => this.requestRender());
    this.controls.addEventListener("start", () => {
      this.userMoved = true;
    });

    this.scene.add(new THREE.HemisphereLight(0xffffff, 0x8a8070, 1.6));
    const sun = new THREE.DirectionalLight(0xffffff, 1.8);
    sun.position.set(0.6, -0.4, 1.0);
    this.scene.add(sun);
    const fill = new THREE.DirectionalLight(0xffffff, 0.5);
    fill.position.set(-0.5, 0.7, 0.3);
    this.scene.add(fill);

    const table = new THREE.Mesh(
      new THREE.PlaneGeometry(0.8, 0.8),
      new THREE.MeshStandardMaterial({ color: TABLE_COLOR, roughness: 0.95 }),
    );
    table.position.z = -0.0005; // just below z = 0, so the resting face does not z-fight
    this.scene.add(table);
    const grid = new THREE.GridHelper(0.8, 16, 0xa59c8a, 0xbdb5a5);
    grid.rotation.x = Math.PI / 2; // GridHelper lies in x-z; the table is x-y
    this.scene.add(grid);

    this.objectFrame.add(new THREE.AxesHelper(0.03), this.graspLayer);
    this.scene.add(this.objectFrame);

    new ResizeObserver(() => this.resize()).observe(container);
    this.listenForPicks();
    this.resize();
  }

  /** How many frames were drawn (tests wait on it changing). */
  get frameCount(): number {
    return this.frames;
  }

  get graspCount(): number {
    return this.entries.length;
  }

  /** The object's axis-aligned box in the world (table) frame, metres; null before a mesh. */
  objectBounds(): { min: number[]; max: number[] } | null {
    if (this.mesh === null) return null;
    this.scene.updateMatrixWorld(true);
    const box = new THREE.Box3().setFromObject(this.mesh, true);
    return { min: box.min.toArray(), max: box.max.toArray() };
  }

  /** Where the object and the drawn grasps land on screen: the corners of their box in
   * normalised device coordinates (inside [-1, 1] when all of it is in view). */
  framedNdcBounds(): { min: number[]; max: number[] } | null {
    if (this.mesh === null) return null;
    this.scene.updateMatrixWorld(true);
    const box = new THREE.Box3().setFromObject(this.mesh, true);
    if (this.entries.length > 0) box.union(new THREE.Box3().setFromObject(this.graspLayer, true));
    const min = [Infinity, Infinity];
    const max = [-Infinity, -Infinity];
    for (const x of [box.min.x, box.max.x]) {
      for (const y of [box.min.y, box.max.y]) {
        for (const z of [box.min.z, box.max.z]) {
          const p = new THREE.Vector3(x, y, z).project(this.camera);
          min[0] = Math.min(min[0], p.x);
          min[1] = Math.min(min[1], p.y);
          max[0] = Math.max(max[0], p.x);
          max[1] = Math.max(max[1], p.y);
        }
      }
    }
    return { min, max };
  }

  onPick(handler: (index: number | null) => void): void {
    this.pickHandler = handler;
  }

  /** Show the object of a GLB (in F_obj) and frame the camera on it. */
  async setMesh(glb: ArrayBuffer): Promise<void> {
    const gltf = await new GLTFLoader().parseAsync(glb, "");
    const material = new THREE.MeshStandardMaterial({
      color: OBJECT_COLOR, metalness: 0.35, roughness: 0.5, side: THREE.DoubleSide,
    });
    gltf.scene.traverse((node) => {
      if (node instanceof THREE.Mesh) {
        node.geometry = toCreasedNormals(node.geometry as THREE.BufferGeometry, CREASE_ANGLE_RAD);
        node.material = material;
      }
    });
    if (this.mesh !== null) {
      this.objectFrame.remove(this.mesh);
      disposeTree(this.mesh);
    }
    this.mesh = gltf.scene;
    this.objectFrame.add(this.mesh);
    this.userMoved = false;
    this.frame();
  }

  /** Show no object (nor its grasps). */
  clearMesh(): void {
    this.clearGrasps();
    if (this.mesh !== null) {
      this.objectFrame.remove(this.mesh);
      disposeTree(this.mesh);
      this.mesh = null;
    }
  }

  /** Rest the object frame on its table `plane` ([a, b, c, d] in F_obj). */
  setPlane(plane: Vec4): void {
    const pose = poseFromPlane(plane);
    this.objectFrame.quaternion.copy(pose.quaternion);
    this.objectFrame.position.set(0, 0, pose.lift);
    if (!this.userMoved) this.frame();
  }

  setGrasps(grasps: DrawnGrasp[], colors: THREE.ColorRepresentation[]): void {
    this.clearGrasps();
    grasps.forEach((grasp, index) => {
      const color = new THREE.Color(colors[index]);
      const material = new THREE.MeshStandardMaterial({
        color, metalness: 0.1, roughness: 0.6, transparent: true, opacity: 1,
      });
      const root = this.hands.build(grasp.spread, material);
      root.position.set(...grasp.position);
      root.quaternion.set(...grasp.quaternion).normalize();
      root.traverse((node) => {
        node.userData.grasp = index;
      });
      const from = new THREE.Vector3(...grasp.pre_grasp_position);
      const to = new THREE.Vector3(...grasp.position);
      const length = from.distanceTo(to);
      const arrow = new THREE.ArrowHelper(
        to.clone().sub(from).normalize(), from, length, color, length * 0.25, length * 0.12,
      );
      this.graspLayer.add(root, arrow);
      this.entries.push({ root, material, arrow, color });
    });
    if (this.userMoved) this.requestRender();
    else this.frame();
  }

  setColor(index: number, color: THREE.ColorRepresentation): void {
    const entry = this.entries[index];
    if (entry === undefined) return;
    entry.color.set(color);
    entry.material.color.set(color);
    entry.arrow.setColor(color);
    this.requestRender();
  }

  /** Highlight one grasp (the others fade) or none. */
  select(index: number | null): void {
    this.entries.forEach((entry, i) => {
      const dim = index !== null && i !== index;
      entry.material.opacity = dim ? DIMMED_OPACITY : 1;
      entry.material.depthWrite = !dim;
      entry.material.emissive.set(i === index ? 0x333333 : 0x000000);
      entry.arrow.visible = !dim;
    });
    this.requestRender();
  }

  clearGrasps(): void {
    for (const entry of this.entries) {
      this.graspLayer.remove(entry.root, entry.arrow);
      entry.material.dispose();
      entry.arrow.dispose();
    }
    this.entries = [];
    this.requestRender();
  }

  requestRender(): void {
    if (this.pending) return;
    this.pending = true;
    requestAnimationFrame(() => {
      this.pending = false;
      this.renderer.render(this.scene, this.camera);
      this.frames += 1;
      this.container.dataset.frames = String(this.frames);
    });
  }

  /**
   * Aim the camera at the object as it rests on the table, and at the drawn grasps when there
   * are some. Done again on each change only until the user moves the camera themselves.
   */
  private frame(): void {
    if (this.mesh === null) {
      this.requestRender();
      return;
    }
    this.scene.updateMatrixWorld(true);
    const box = new THREE.Box3().setFromObject(this.mesh);
    let margin = EMPTY_MARGIN_M;
    if (this.entries.length > 0) {
      box.union(new THREE.Box3().setFromObject(this.graspLayer));
      margin = 0;
    }
    const sphere = box.getBoundingSphere(new THREE.Sphere());
    // The narrower of the two fields of view: a tall, narrow view (a phone, a split
    // window) cut the hands off left and right when only the vertical one counted.
    const halfFov = THREE.MathUtils.degToRad(this.camera.fov / 2);
    const halfWidth = Math.atan(Math.tan(halfFov) * this.camera.aspect);
    const distance = (sphere.radius + margin) / Math.sin(Math.min(halfFov, halfWidth));
    const direction = new THREE.Vector3(0.75, -1.0, 0.8).normalize();
    this.controls.target.copy(sphere.center);
    this.camera.position.copy(sphere.center).addScaledVector(direction, distance);
    this.camera.near = distance / 100;
    this.camera.far = distance * 20;
    this.camera.updateProjectionMatrix();
    this.controls.update();
    this.requestRender();
  }

  private resize(): void {
    const width = Math.max(1, this.container.clientWidth);
    const height = Math.max(1, this.container.clientHeight);
    this.renderer.setSize(width, height);
    this.camera.aspect = width / height;
    this.camera.updateProjectionMatrix();
    if (!this.userMoved) this.frame(); // the framing depends on the aspect
    else this.requestRender();
  }

  private listenForPicks(): void {
    const canvas = this.renderer.domElement;
    const raycaster = new THREE.Raycaster();
    let down: { x: number; y: number } | null = null;
    canvas.addEventListener("pointerdown", (event) => {
      down = { x: event.clientX, y: event.clientY };
    });
    canvas.addEventListener("pointerup", (event) => {
      if (down === null) return;
      const moved = Math.hypot(event.clientX - down.x, event.clientY - down.y);
      down = null;
      if (moved > CLICK_SLOP_PX) return; // an orbit drag, not a click
      const rect = canvas.getBoundingClientRect();
      const ndc = new THREE.Vector2(
        ((event.clientX - rect.left) / rect.width) * 2 - 1,
        -((event.clientY - rect.top) / rect.height) * 2 + 1,
      );
      raycaster.setFromCamera(ndc, this.camera);
      const hands = this.entries.map((entry) => entry.root);
      const hit = raycaster.intersectObjects(hands, true)[0];
      this.pickHandler(hit === undefined ? null : (hit.object.userData.grasp as number));
    });
  }
}

function disposeTree(root: THREE.Object3D): void {
  root.traverse((node) => {
    if (node instanceof THREE.Mesh) {
      node.geometry.dispose();
    }
  });
}
