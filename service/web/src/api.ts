// The HTTP API of design.md section 9, as the viewer uses it: typed bodies, the bearer token
// kept in sessionStorage, and every error turned into an ApiError carrying the problem+json
// document (RFC 9457) so the page can show the service's own `detail`.

export type Vec3 = [number, number, number];
export type Vec4 = [number, number, number, number];
export type QueueState = "pending" | "running" | "done" | "failed";

export interface StablePose {
  index: number;
  plane: Vec4;
  probability: number;
}

export interface ObjectInfo {
  id: string;
  name: string;
  source: string;
  stable_poses: StablePose[];
  mass_kg: number;
  material: string;
  extents_m: Vec3;
  active_model_version: number | null;
}

export interface ObjectList {
  objects: ObjectInfo[];
  next_cursor: string | null;
}

export interface SampleRequest {
  stable_pose: number;
  n: number;
  validate: boolean;
  seed?: number;
  min_score?: number;
}

export interface Grasp {
  position: Vec3;
  quaternion: Vec4;
  spread: number;
  pre_grasp_position: Vec3;
  approach: Vec3;
  score: number | null;
  id?: string | null;
}

export interface SampleResponse {
  object_id: string;
  model_version: number;
  ranked: boolean;
  stable_pose: number | null;
  table_plane: Vec4;
  requested: number;
  complete: boolean;
  detail: string | null;
  batch_id: string | null;
  grasps: Grasp[];
}

export interface Outcome {
  success: boolean;
  reason: string;
  lift_height_m: number;
  slip_m: number;
  slip_deg: number;
  contacts: number;
  sim_seconds: number;
  wall_seconds: number;
  sim_version: string;
  quality?: number | null;
}

export interface GraspRecord {
  id: string;
  status: QueueState;
  attempts: number;
  last_error: string | null;
  outcome: Outcome | null;
}

export interface PrimitiveIn {
  position: Vec3;
  quaternion: Vec4;
  spread: number;
  stable_pose?: number;
  table_plane?: Vec4;
  grasp_type?: string;
}

export interface PrimitivesAccepted {
  stored: number;
  duplicates: number;
  training_job: string;
}

export interface Job {
  id: string;
  kind: string;
  object_id: string;
  status: QueueState;
  progress: number;
  attempts: number;
  max_attempts: number;
  result: Record<string, unknown> | null;
  error: string | null;
  last_error: string | null;
}

export interface Readiness {
  status: string;
  auth: "open" | "tokens";
  models: Record<string, number>;
}

/** What `GET /viewer/gripper.json` serves: the constants of `grasp/gripper.py`. */
export interface GripperDims {
  grip_frame_offset_m: number;
  palm_radius_m: number;
  palm_depth_m: number;
  spread_axis_offset_m: number;
  knuckle_length_m: number;
  proximal_length_m: number;
  distal_length_m: number;
  finger_width_m: number;
  finger_thickness_m: number;
  pre_grasp_distance_m: number;
  spread_range_rad: [number, number];
}

export interface Problem {
  type: string;
  title: string;
  status: number;
  detail: string;
  field?: string | null;
  instance?: string | null;
}

export class ApiError extends Error {
  readonly problem: Problem;

  constructor(problem: Problem) {
    super(`${problem.status} ${problem.title}: ${problem.detail}`);
    this.name = "ApiError";
    this.problem = problem;
  }
}

const TOKEN_KEY = "hgg.token";

export function storedToken(): string {
  return sessionStorage.getItem(TOKEN_KEY) ?? "";
}

export function storeToken(token: string): void {
  const clean = token.trim();
  if (clean) {
    sessionStorage.setItem(TOKEN_KEY, clean);
  } else {
    sessionStorage.removeItem(TOKEN_KEY);
  }
}

function headers(json: boolean): Headers {
  const out = new Headers({ Accept: "application/json, application/problem+json" });
  const token = storedToken();
  if (token) out.set("Authorization", `Bearer ${token}`);
  if (json) out.set("Content-Type", "application/json");
  return out;
}

async function problemOf(response: Response, method: string, path: string): Promise<ApiError> {
  const fallback: Problem = {
    type: "about:blank",
    title: response.statusText || "Error",
    status: response.status,
    detail: `${method} ${path} answered ${response.status}`,
    instance: path,
  };
  const text = await response.text();
  try {
    const body = JSON.parse(text) as Partial<Problem>;
    if (typeof body.detail === "string") {
      return new ApiError({ ...fallback, ...body } as Problem);
    }
  } catch {
    // Not JSON (a proxy's HTML page, say): keep the status line and the text's start.
  }
  if (text.trim()) fallback.detail = `${fallback.detail}: ${text.trim().slice(0, 200)}`;
  return new ApiError(fallback);
}

async function send(method: string, path: string, body?: unknown): Promise<Response> {
  let response: Response;
  try {
    response = await fetch(path, {
      method,
      headers: headers(body !== undefined),
      body: body === undefined ? undefined : JSON.stringify(body),
      cache: "no-store",
    });
  } catch (err) {
    throw new ApiError({
      type: "about:blank",
      title: "Service unreachable",
      status: 0,
      detail: `${method} ${path} failed: ${err instanceof Error ? err.message : String(err)}`,
      instance: path,
    });
  }
  if (!response.ok) throw await problemOf(response, method, path);
  return response;
}

async function json<T>(method: string, path: string, body?: unknown): Promise<T> {
  return (await (await send(method, path, body)).json()) as T;
}

const enc = encodeURIComponent;

export const api = {
  readiness: () => json<Readiness>("GET", "/readyz"),
  gripper: () => json<GripperDims>("GET", "/viewer/gripper.json"),
  object: (id: string) => json<ObjectInfo>("GET", `/objects/${enc(id)}`),

  /** Every registered object, following the list's cursor. */
  async objects(): Promise<ObjectInfo[]> {
    const out: ObjectInfo[] = [];
    let cursor: string | null = null;
    do {
      const query: string = cursor === null ? "" : `?cursor=${enc(cursor)}`;
      const page: ObjectList = await json<ObjectList>("GET", `/objects${query}`);
      out.push(...page.objects);
      cursor = page.next_cursor;
    } while (cursor !== null);
    return out;
  },

  async mesh(id: string): Promise<ArrayBuffer> {
    return (await send("GET", `/objects/${enc(id)}/mesh`)).arrayBuffer();
  },

  sample: (id: string, body: SampleRequest) =>
    json<SampleResponse>("POST", `/objects/${enc(id)}/grasps`, body),
  grasp: (id: string) => json<GraspRecord>("GET", `/grasps/${enc(id)}`),
  addPrimitives: (id: string, primitives: PrimitiveIn[]) =>
    json<PrimitivesAccepted>("POST", `/objects/${enc(id)}/primitives`, { primitives }),
  job: (id: string) => json<Job>("GET", `/jobs/${enc(id)}`),
};
