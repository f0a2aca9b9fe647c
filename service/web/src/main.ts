// The viewer page: pick an object and a stable pose, see it on its table, sample grasps and
// watch their simulated validation, upload primitives and watch the training job.

import "./style.css";

import {
  api,
  ApiError,
  type GraspRecord,
  type GripperDims,
  type Grasp,
  type Job,
  type ObjectInfo,
  type PrimitivesAccepted,
  type SampleRequest,
  type SampleResponse,
  storedToken,
  storeToken,
} from "./api";
import { fingerBases, type FingerBase } from "./gripper";
import { CsvError, parsePrimitivesCsv } from "./primitives";
import { GraspScene } from "./scene";

const POLL_INTERVAL_MS = 1000;
const POLL_CONCURRENCY = 6;
const MAX_ERRORS_SHOWN = 5;

const COLORS = {
  pending: "#9ca3af",
  success: "#16a34a",
  failure: "#dc2626",
  trialError: "#a21caf",
};
/** Grasps without a score get one of these each, so that overlapping hands can be told apart
 * and matched to their row (no green, red or grey: those mean outcomes). */
const UNSCORED_PALETTE = [
  "#1f77b4", "#ff7f0e", "#9467bd", "#8c564b", "#e377c2", "#17becf", "#bcbd22", "#393b79",
  "#e6550d", "#7b4173",
];
/** Viridis stops for scores in [0, 1]. */
const SCORE_RAMP = ["#440154", "#3b528b", "#21918c", "#5ec962", "#fde725"];

interface GraspView {
  index: number;
  grasp: Grasp;
  record: GraspRecord | null;
}

interface State {
  objects: ObjectInfo[];
  object: ObjectInfo | null;
  pose: number;
  grasps: GraspView[];
  response: SampleResponse | null;
  selected: number | null;
  /** Bumped when the grasps on screen are replaced, so stale polls stop. */
  generation: number;
  /** Bumped by each primitives upload: only the newest one's job is followed. */
  jobWatch: number;
}

declare global {
  interface Window {
    /** A small handle for the browser tests: the page's gripper geometry, frame count and
     * where the object rests. */
    hggViewer?: {
      fingerBases(spreadRad: number): FingerBase[];
      frames(): number;
      objectBounds(): { min: number[]; max: number[] } | null;
      framedNdcBounds(): { min: number[]; max: number[] } | null;
    };
  }
}

const state: State = {
  objects: [],
  object: null,
  pose: 0,
  grasps: [],
  response: null,
  selected: null,
  generation: 0,
  jobWatch: 0,
};

function $<T extends HTMLElement>(id: string): T {
  const el = document.getElementById(id);
  if (el === null) throw new Error(`the page lacks #${id}`);
  return el as T;
}

function el<K extends keyof HTMLElementTagNameMap>(
  tag: K,
  attrs: Record<string, string> = {},
  ...children: (Node | string)[]
): HTMLElementTagNameMap[K] {
  const node = document.createElement(tag);
  for (const [key, value] of Object.entries(attrs)) node.setAttribute(key, value);
  node.append(...children);
  return node;
}

const ui = {
  status: $<HTMLSpanElement>("service-status"),
  token: $<HTMLInputElement>("token"),
  errors: $<HTMLDivElement>("errors"),
  objectSelect: $<HTMLSelectElement>("object-select"),
  poseSelect: $<HTMLSelectElement>("pose-select"),
  facts: $<HTMLDListElement>("object-facts"),
  sampleForm: $<HTMLFormElement>("sample-form"),
  sampleN: $<HTMLInputElement>("sample-n"),
  sampleSeed: $<HTMLInputElement>("sample-seed"),
  sampleMinScore: $<HTMLInputElement>("sample-min-score"),
  sampleValidate: $<HTMLInputElement>("sample-validate"),
  sampleButton: $<HTMLButtonElement>("sample-button"),
  sampleSummary: $<HTMLParagraphElement>("sample-summary"),
  legend: $<HTMLDivElement>("legend"),
  graspList: $<HTMLTableSectionElement>("grasp-list"),
  details: $<HTMLDListElement>("grasp-details"),
  detailsCard: $<HTMLElement>("details-card"),
  detailsClose: $<HTMLButtonElement>("details-close"),
  primitivesForm: $<HTMLFormElement>("primitives-form"),
  primitivesFile: $<HTMLInputElement>("primitives-file"),
  jobStatus: $<HTMLDivElement>("job-status"),
  view: $<HTMLDivElement>("view"),
};

let scene: GraspScene | null = null;

// ------------------------------------------------------------------------------ errors

function showError(err: unknown): void {
  let title = "Error";
  let detail = String(err);
  let extra = "";
  if (err instanceof ApiError) {
    const p = err.problem;
    if (p.status === 0 || p.status === 503) void refreshStatus(); // the pill must not say ready
    title = p.status ? `${p.status} ${p.title}` : p.title;
    detail = p.detail;
    extra = [p.field ? `field: ${p.field}` : "", p.instance ? `at ${p.instance}` : ""]
      .filter(Boolean)
      .join(", ");
  } else if (err instanceof Error) {
    title = err.name === "CsvError" ? "Bad CSV" : err.name;
    detail = err.message;
  }
  const close = el("button", { type: "button", class: "close", "aria-label": "dismiss" }, "\u00d7");
  const box = el(
    "div",
    { class: "error" },
    el("strong", {}, title),
    el("span", { class: "detail" }, ` ${detail}`),
    ...(extra ? [el("span", { class: "where" }, ` (${extra})`)] : []),
    close,
  );
  close.addEventListener("click", () => box.remove());
  ui.errors.prepend(box);
  while (ui.errors.children.length > MAX_ERRORS_SHOWN) ui.errors.lastElementChild?.remove();
}

/** Work waiting while a pointer button is held (`afterPointer`); null when none is. */
let held: (() => void)[] | null = null;

/** Run `work` now, or after the held button's release and the click it makes: work that
 *  moves the panel (a banner removed, the object's facts shown) under a pressed button lost
 *  that click (Sample pressed right after a token was pasted: the field's blur applied it). */
function afterPointer(work: () => void): void {
  if (held === null) work();
  else held.push(work);
}

/** Remove these banners (once no button is held). */
function dropErrors(boxes: Element[]): void {
  afterPointer(() => boxes.forEach((box) => box.remove()));
}

// ----------------------------------------------------------------------------- formats

const mm = (m: number) => `${(m * 1000).toFixed(1)}`;
const vecMm = (v: number[]) => `[${v.map(mm).join(", ")}] mm`;
const vec = (v: number[], digits = 3) => `[${v.map((x) => x.toFixed(digits)).join(", ")}]`;
const deg = (rad: number) => `${((rad * 180) / Math.PI).toFixed(1)} deg`;

function scoreColor(score: number): string {
  const t = Math.min(1, Math.max(0, score)) * (SCORE_RAMP.length - 1);
  const i = Math.min(SCORE_RAMP.length - 2, Math.floor(t));
  const a = hexRgb(SCORE_RAMP[i]);
  const b = hexRgb(SCORE_RAMP[i + 1]);
  const f = t - i;
  const mix = a.map((c, k) => Math.round(c + (b[k] - c) * f));
  return `#${mix.map((c) => c.toString(16).padStart(2, "0")).join("")}`;
}

/** A colour chip. Styled through the CSSOM: the page's CSP refuses style attributes. */
function swatch(color: string): HTMLSpanElement {
  const chip = el("span", { class: "swatch" });
  chip.style.background = color;
  return chip;
}

function hexRgb(hex: string): number[] {
  return [1, 3, 5].map((i) => parseInt(hex.slice(i, i + 2), 16));
}

/** The grasp's colour and a short label: validation outcome when asked for (the score is in
 *  its own column: a grasp not validated has no outcome), else whether it is scored. */
function look(view: GraspView): { color: string; label: string } {
  const record = view.record;
  if (view.grasp.id) {
    if (record === null || record.status === "pending") {
      return { color: COLORS.pending, label: "pending" };
    }
    if (record.status === "running") return { color: COLORS.pending, label: "running" };
    if (record.status === "failed") return { color: COLORS.trialError, label: "trial error" };
    if (record.outcome?.success) return { color: COLORS.success, label: "success" };
    return { color: COLORS.failure, label: record.outcome?.reason ?? "failure" };
  }
  if (view.grasp.score === null) {
    return { color: UNSCORED_PALETTE[view.index % UNSCORED_PALETTE.length], label: "unscored" };
  }
  return { color: scoreColor(view.grasp.score), label: "not validated" };
}

// ------------------------------------------------------------------------------ status

async function refreshStatus(): Promise<void> {
  try {
    const ready = await api.readiness();
    ui.status.textContent = `ready, ${ready.auth === "open" ? "open mode (no token needed)" : "tokens required"}`;
    ui.status.className = "pill ok";
  } catch (err) {
    // A network failure is an ApiError of status 0 too (`api.send`).
    ui.status.textContent =
      err instanceof ApiError && err.problem.status !== 0
        ? `not ready: ${err.problem.detail}`
        : "service unreachable";
    ui.status.className = "pill bad";
  }
}

// ----------------------------------------------------------------------------- objects

/** What the address names; the pose as written (`pose=abc` is not pose 0). */
function readHash(): { object: string | null; pose: string | null } {
  const params = new URLSearchParams(location.hash.slice(1));
  return { object: params.get("object"), pose: params.get("pose") };
}

function unknownPose(object: ObjectInfo, pose: string): Error {
  return new Error(`no stable pose "${pose}" (from the address) for ${object.id}; showing pose ${state.pose}`);
}

function writeHash(): void {
  if (state.object === null) return;
  const params = new URLSearchParams({ object: state.object.id, pose: String(state.pose) });
  history.replaceState(null, "", `#${params}`);
}

async function loadObjects(): Promise<void> {
  state.objects = await api.objects();
  ui.objectSelect.replaceChildren(
    ...state.objects.map((o) =>
      el("option", { value: o.id }, o.name === o.id ? o.id : `${o.id} (${o.name})`),
    ),
  );
  if (state.objects.length === 0) {
    ui.objectSelect.append(el("option", { value: "" }, "no objects registered"));
    return;
  }
  const wanted = readHash();
  const start = state.objects.find((o) => o.id === wanted.object) ?? state.objects[0];
  if (wanted.object !== null && wanted.object !== start.id) {
    showError(new Error(`no object "${wanted.object}" (from the address) is registered; showing ${start.id}`));
  }
  ui.objectSelect.value = start.id;
  await selectObject(start.id, wanted.object === start.id ? wanted.pose : null);
}

/** The address changed on a loaded page (edited, back or forward, a link): show what it
 *  names. `writeHash` replaces the entry without a `hashchange`, so only those come here. */
async function followHash(): Promise<void> {
  const wanted = readHash();
  if (wanted.object === null || state.object === null) return;
  if (!state.objects.some((o) => o.id === wanted.object)) {
    writeHash(); // the address names what is shown again
    throw new Error(`no object "${wanted.object}" (from the address) is registered; showing ${state.object.id}`);
  }
  if (wanted.object !== state.object.id) {
    ui.objectSelect.value = wanted.object;
    await selectObject(wanted.object, wanted.pose);
    return;
  }
  const known = state.object.stable_poses.find((p) => String(p.index) === wanted.pose);
  if (known !== undefined && known.index !== state.pose) {
    state.pose = known.index;
    ui.poseSelect.value = String(state.pose);
    clearGrasps();
  }
  applyPose(); // an unknown pose: the address goes back to the shown one
  if (known === undefined && wanted.pose !== null) throw unknownPose(state.object, wanted.pose);
}

/** Show no object: what is on screen was fetched with another token. */
function clearObjects(): void {
  clearGrasps();
  state.objects = [];
  state.object = null;
  state.jobWatch += 1;
  ui.objectSelect.replaceChildren(el("option", { value: "" }, "none loaded"));
  ui.poseSelect.replaceChildren();
  ui.facts.replaceChildren();
  ui.jobStatus.replaceChildren();
  scene?.clearMesh();
  delete document.body.dataset.object;
  delete document.body.dataset.mesh;
}

function renderFacts(object: ObjectInfo): void {
  const rows: [string, string][] = [
    ["material", object.material],
    ["mass", `${(object.mass_kg * 1000).toFixed(0)} g`],
    ["extents", vecMm(object.extents_m)],
    ["model", object.active_model_version === null ? "none yet" : `v${object.active_model_version}`],
  ];
  ui.facts.replaceChildren(...rows.flatMap(([k, v]) => [el("dt", {}, k), el("dd", {}, v)]));
}

/** Show object `id` in stable pose `pose` (as the address writes it; null: its first one). */
async function selectObject(id: string, pose: string | null): Promise<void> {
  document.body.dataset.mesh = "loading";
  clearGrasps();
  let object: ObjectInfo;
  try {
    object = await api.object(id);
  } catch (err) {
    // The picker must keep naming the object the page shows (and samples).
    if (state.object !== null) {
      ui.objectSelect.value = state.object.id;
      document.body.dataset.mesh = "ready";
    }
    throw err;
  }
  state.object = object;
  renderFacts(object);
  ui.poseSelect.replaceChildren(
    ...object.stable_poses.map((p) =>
      el("option", { value: String(p.index) }, `${p.index}: p = ${p.probability.toFixed(2)}, plane ${vec(p.plane, 2)}`),
    ),
  );
  const known = object.stable_poses.find((p) => String(p.index) === pose);
  state.pose = known?.index ?? object.stable_poses[0]?.index ?? 0;
  ui.poseSelect.value = String(state.pose);
  const glb = await api.mesh(id);
  if (state.object?.id !== id || scene === null) return; // another object was picked meanwhile
  await scene.setMesh(glb);
  applyPose();
  if (known === undefined && pose !== null) showError(unknownPose(object, pose));
  document.body.dataset.object = id;
  document.body.dataset.mesh = "ready";
}

function applyPose(): void {
  const plane = state.object?.stable_poses.find((p) => p.index === state.pose)?.plane;
  if (plane !== undefined && scene !== null) scene.setPlane(plane);
  writeHash();
}

// ------------------------------------------------------------------------------ grasps

function clearGrasps(): void {
  state.generation += 1;
  state.grasps = [];
  state.response = null;
  state.selected = null;
  scene?.clearGrasps();
  ui.graspList.replaceChildren();
  ui.sampleSummary.textContent = "";
  renderDetails();
  document.body.dataset.grasps = "0";
}

function sampleRequest(): SampleRequest {
  const n = Number(ui.sampleN.value);
  if (!Number.isInteger(n) || n < 1) throw new Error("n must be a whole number of grasps, 1 or more");
  const body: SampleRequest = { stable_pose: state.pose, n, validate: ui.sampleValidate.checked };
  if (ui.sampleSeed.value !== "") {
    const seed = Number(ui.sampleSeed.value);
    if (!Number.isSafeInteger(seed) || seed < 0) {
      // Larger ones would be rounded by the page's numbers and sent as another seed.
      throw new Error(`seed must be a whole number from 0 to ${Number.MAX_SAFE_INTEGER} here`);
    }
    body.seed = seed;
  }
  if (ui.sampleMinScore.value !== "") body.min_score = Number(ui.sampleMinScore.value);
  return body;
}

async function sample(): Promise<void> {
  if (state.object === null || scene === null) throw new Error("no object is shown to sample");
  const objectId = state.object.id;
  const body = sampleRequest();
  const asked = state.generation; // a pose or object picked meanwhile bumps it
  ui.sampleButton.disabled = true;
  document.body.dataset.sampling = "1";
  try {
    const response = await api.sample(objectId, body);
    if (ui.status.classList.contains("bad")) void refreshStatus(); // it answers again
    if (state.generation !== asked) return; // these grasps belong to another pose or object
    clearGrasps();
    state.response = response;
    state.grasps = response.grasps.map((grasp, index) => ({ index, grasp, record: null }));
    scene.setGrasps(
      response.grasps,
      state.grasps.map((v) => look(v).color),
    );
    renderList();
    renderSummary();
    document.body.dataset.grasps = String(state.grasps.length);
    if (state.grasps.some((v) => v.grasp.id)) void pollGrasps(state.generation);
  } finally {
    ui.sampleButton.disabled = false;
    delete document.body.dataset.sampling;
  }
}

function renderSummary(): void {
  const r = state.response;
  if (r === null) return;
  const counts = new Map<string, number>();
  for (const view of state.grasps) {
    if (!view.grasp.id) continue;
    const { label } = look(view);
    const key = ["pending", "running", "success", "trial error"].includes(label) ? label : "failure";
    counts.set(key, (counts.get(key) ?? 0) + 1);
  }
  const parts = [
    `${r.grasps.length} of ${r.requested} grasps`,
    `model v${r.model_version}`,
    r.ranked ? "ranked" : "unranked",
  ];
  if (counts.size > 0) parts.push([...counts].map(([k, v]) => `${v} ${k}`).join(", "));
  ui.sampleSummary.textContent = parts.join(" \u00b7 ") + (r.detail ? ` \u2014 ${r.detail}` : "");
}

function renderList(): void {
  ui.graspList.replaceChildren(
    ...state.grasps.map((view, index) => {
      const { color, label } = look(view);
      const row = el(
        "tr",
        {
          class: "grasp-row",
          "data-index": String(index),
          ...(view.grasp.id ? { "data-grasp-id": view.grasp.id } : {}),
        },
        el("td", {}, String(index + 1)),
        el("td", {}, view.grasp.score === null ? "\u2013" : view.grasp.score.toFixed(3)),
        el("td", {}, deg(view.grasp.spread)),
        el("td", {}, swatch(color), ` ${label}`),
      );
      if (index === state.selected) row.classList.add("selected");
      row.addEventListener("click", () => select(index));
      return row;
    }),
  );
}

function updateRow(index: number): void {
  const row = ui.graspList.children[index];
  const view = state.grasps[index];
  if (row === undefined || view === undefined) return;
  const { color, label } = look(view);
  const cell = row.lastElementChild;
  cell?.replaceChildren(swatch(color), ` ${label}`);
}

function select(index: number | null): void {
  state.selected = index;
  scene?.select(index);
  for (const row of ui.graspList.children) {
    row.classList.toggle("selected", Number((row as HTMLElement).dataset.index) === index);
  }
  if (index !== null) {
    (ui.graspList.children[index] as HTMLElement | undefined)?.scrollIntoView({ block: "nearest" });
  }
  renderDetails();
}

function renderDetails(): void {
  const view = state.selected === null ? undefined : state.grasps[state.selected];
  ui.detailsCard.hidden = view === undefined;
  if (view === undefined) {
    ui.details.replaceChildren();
    return;
  }
  const g = view.grasp;
  const rows: [string, string][] = [
    ["grasp", `#${(state.selected ?? 0) + 1}${g.id ? ` (id ${g.id})` : ""}`],
    ["position", vecMm(g.position)],
    ["quaternion", vec(g.quaternion, 4)],
    ["spread", `${g.spread.toFixed(4)} rad (${deg(g.spread)})`],
    ["approach", vec(g.approach)],
    ["pre-grasp", vecMm(g.pre_grasp_position)],
    ["score", g.score === null ? "none (no evaluator)" : g.score.toFixed(4)],
  ];
  const record = view.record;
  if (g.id) rows.push(["status", record?.status ?? "pending"]);
  if (record?.outcome) {
    const o = record.outcome;
    rows.push(
      ["outcome", o.success ? "success" : `failure: ${o.reason}`],
      ["lift height", `${mm(o.lift_height_m)} mm`],
      ["slip", `${mm(o.slip_m)} mm, ${o.slip_deg.toFixed(1)} deg`],
      ["contacts", String(o.contacts)],
      ["sim / wall", `${o.sim_seconds.toFixed(2)} s / ${o.wall_seconds.toFixed(2)} s`],
      ["simulator", o.sim_version],
    );
    if (o.quality !== undefined && o.quality !== null) rows.push(["quality", o.quality.toFixed(3)]);
  }
  if (record?.last_error) rows.push(["last error", record.last_error]);
  if (record && record.attempts > 0) rows.push(["attempts", String(record.attempts)]);
  ui.details.replaceChildren(...rows.flatMap(([k, v]) => [el("dt", {}, k), el("dd", {}, v)]));
}

function renderLegend(): void {
  const item = (color: string, label: string) =>
    el("span", { class: "legend-item" }, swatch(color), ` ${label}`);
  const ramp = el("span", { class: "ramp" });
  ramp.style.background = `linear-gradient(90deg, ${SCORE_RAMP.join(", ")})`;
  ui.legend.replaceChildren(
    el("span", { class: "legend-item" }, "score 0 ", ramp, " 1"),
    el("span", { class: "legend-item" }, ...UNSCORED_PALETTE.slice(0, 3).map(swatch), " unscored"),
    item(COLORS.pending, "pending"),
    item(COLORS.success, "success"),
    item(COLORS.failure, "failure"),
    item(COLORS.trialError, "trial error"),
  );
}

const sleep = (ms: number) => new Promise((resolve) => setTimeout(resolve, ms));

/** Poll `GET /grasps/{id}` for the validated grasps until each is done or failed. */
async function pollGrasps(generation: number): Promise<void> {
  while (generation === state.generation) {
    const open = state.grasps
      .map((view, index) => ({ view, index }))
      .filter(({ view }) => view.grasp.id && !["done", "failed"].includes(view.record?.status ?? ""));
    if (open.length === 0) return;
    await sleep(POLL_INTERVAL_MS);
    for (let i = 0; i < open.length && generation === state.generation; i += POLL_CONCURRENCY) {
      const batch = open.slice(i, i + POLL_CONCURRENCY);
      let records: GraspRecord[];
      try {
        records = await Promise.all(batch.map(({ view }) => api.grasp(view.grasp.id as string)));
      } catch (err) {
        showError(err);
        return; // a broken poll is reported once, not every second
      }
      if (generation !== state.generation) return;
      records.forEach((record, k) => {
        const { view, index } = batch[k];
        const before = view.record?.status;
        view.record = record;
        if (record.status !== before) {
          scene?.setColor(index, look(view).color);
          updateRow(index);
          if (index === state.selected) renderDetails();
        }
      });
      renderSummary();
    }
  }
}

// -------------------------------------------------------------------------- primitives

async function uploadPrimitives(): Promise<void> {
  if (state.object === null) throw new Error("no object is shown to add primitives to");
  const file = ui.primitivesFile.files?.[0];
  if (file === undefined) throw new CsvError("choose a CSV file first");
  const { primitives, lines } = parsePrimitivesCsv(await file.text());
  const objectId = state.object.id;
  let accepted: PrimitivesAccepted;
  try {
    accepted = await api.addPrimitives(objectId, primitives);
  } catch (err) {
    // The service names primitives[i]; the operator has the file: say which line.
    if (err instanceof ApiError) {
      const row = /^primitives\[(\d+)\]/.exec(err.problem.field ?? "");
      const line = row === null ? undefined : lines[Number(row[1])];
      const detail = `${file.name} line ${line}: ${err.problem.detail}`;
      if (line !== undefined) throw new ApiError({ ...err.problem, detail });
    }
    throw err;
  }
  const again = accepted.duplicates > 0 ? ` (${accepted.duplicates} it had already, left out)` : "";
  let queued = "training queued";
  if (accepted.stored === 0) {
    // Nothing new: the answer names the job that covers them, a new one only after a failed one.
    const { status } = await api.job(accepted.training_job);
    if (status !== "pending") queued = `nothing queued: the training job below (${status}) covers them`;
  }
  const stored = `${accepted.stored} primitives stored for ${objectId}${again}; ${queued}`;
  ui.jobStatus.replaceChildren(el("p", { class: "summary" }, stored));
  state.jobWatch += 1; // an earlier upload's watch stops (it is often the same job)
  await watchJob(accepted.training_job, objectId, stored, state.jobWatch);
}

function renderJob(job: Job, note: string): void {
  const rows: [string, string][] = [
    ["job", `${job.kind} ${job.id}`],
    ["status", job.status],
    ["progress", `${Math.round(job.progress * 100)} %`],
    ["attempts", `${job.attempts} of ${job.max_attempts}`],
  ];
  if (job.error) rows.push(["error", job.error]);
  else if (job.last_error) rows.push(["last error", job.last_error]);
  for (const [key, value] of Object.entries(job.result ?? {})) {
    rows.push([key.replaceAll("_", " "), typeof value === "string" ? value : JSON.stringify(value)]);
  }
  const bar = el("progress", { max: "1", value: String(job.progress) });
  ui.jobStatus.replaceChildren(
    el("p", { class: "summary" }, note),
    bar,
    el(
      "dl",
      { class: `facts job ${job.status}`, "data-status": job.status },
      ...rows.flatMap(([k, v]) => [el("dt", {}, k), el("dd", {}, v)]),
    ),
  );
}

async function watchJob(jobId: string, objectId: string, note: string, watch: number): Promise<void> {
  while (watch === state.jobWatch) {
    const job = await api.job(jobId);
    if (watch !== state.jobWatch) return;
    renderJob(job, note);
    if (job.status === "done" || job.status === "failed") {
      if (state.object?.id === objectId) {
        state.object = await api.object(objectId);
        renderFacts(state.object);
      }
      return;
    }
    await sleep(POLL_INTERVAL_MS);
  }
}

// ------------------------------------------------------------------------------- wiring

/** The token application under way (`applyToken`), its failure already shown; else null. */
let tokenApplying: Promise<void> | null = null;

/** Use the token in the field if it is not the one in use yet; what to wait for (null:
 *  nothing). Its `change` comes on blur only: a click on Sample right after a paste came
 *  first, or raced the objects' reload. */
function applyToken(): Promise<void> | null {
  if (ui.token.value.trim() === storedToken()) return tokenApplying;
  storeToken(ui.token.value);
  const earlier = [...ui.errors.children]; // the other token's
  const work = (async () => {
    await refreshStatus();
    try {
      await loadObjects();
    } catch (err) {
      clearObjects();
      throw err;
    } finally {
      dropErrors(earlier);
    }
  })();
  const applying: Promise<void> = work
    .catch(() => undefined) // shown once, by the caller that started it
    .then(() => {
      if (tokenApplying === applying) tokenApplying = null;
    });
  tokenApplying = applying;
  return work;
}

/** An action of the page: run with the token in the field; its failure shown, its success
 *  clears the errors shown before it (not those it shows itself). */
function guarded(work: () => Promise<void>): () => void {
  return () => {
    const earlier = [...ui.errors.children];
    const applying = applyToken(); // else the action starts now, with the page as it is
    (applying === null ? work() : applying.then(work))
      .then(() => dropErrors(earlier))
      .catch(showError);
  };
}

async function boot(): Promise<void> {
  ui.token.value = storedToken();
  renderLegend();
  renderDetails();
  // On blur or Enter; a blur by a pressed button waits: an action applies the token first.
  ui.token.addEventListener("change", () => afterPointer(() => void applyToken()?.catch(showError)));
  window.addEventListener("pointerdown", () => (held ??= []), true);
  for (const type of ["pointerup", "pointercancel"]) {
    window.addEventListener(
      type,
      () => {
        const waiting = held ?? [];
        held = null;
        setTimeout(() => waiting.forEach((work) => work())); // after this release's click
      },
      true,
    );
  }
  ui.objectSelect.addEventListener("change", guarded(() => selectObject(ui.objectSelect.value, null)));
  ui.detailsClose.addEventListener("click", () => select(null));
  window.addEventListener("hashchange", guarded(followHash));
  ui.poseSelect.addEventListener("change", () => {
    state.pose = Number(ui.poseSelect.value);
    clearGrasps();
    applyPose();
  });
  ui.sampleForm.addEventListener("submit", (event) => {
    event.preventDefault();
    guarded(sample)();
  });
  ui.primitivesForm.addEventListener("submit", (event) => {
    event.preventDefault();
    guarded(uploadPrimitives)();
  });

  await refreshStatus();
  const dims: GripperDims = await api.gripper();
  scene = new GraspScene(ui.view, dims);
  scene.onPick((index) => select(index));
  window.hggViewer = {
    fingerBases: (spreadRad: number) => fingerBases(dims, spreadRad),
    frames: () => scene?.frameCount ?? 0,
    objectBounds: () => scene?.objectBounds() ?? null,
    framedNdcBounds: () => scene?.framedNdcBounds() ?? null,
  };
  await loadObjects();
  document.body.dataset.ready = "1";
}

boot().catch((err) => {
  showError(err);
  document.body.dataset.ready = "error";
});
