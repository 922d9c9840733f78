// trajgen dashboard: one ES module, no build step, same origin as the API (no CORS).
//
// Sections: constants, API (the only code that talks to the service), state and inputs,
// planning requests, goal selection, drawing (the only code that touches a canvas), pointer
// interaction, metrics, errors, start-up. Every range limit comes from GET /v1/model; the vehicle
// profile's defaults and bounds come from the service's own schema (/openapi.json) unless
// /v1/model has them.

// ------------------------------------------------------------------------------------ constants

const TOKEN_KEY = "trajgen.token";
const METRICS_POLL_MS = 2000;
const METRICS_WINDOW = 6;           // snapshots (about 10 s) behind the p50/p99 and rows figures
const SPARK_POINTS = 60;
// The server's default deadline is short; the first request of a new variant (other refine
// steps, vehicle, states) compiles it, which takes seconds (docs/service.md, known limitation).
const REQUEST_TIMEOUT_MS = 30000;
const START_GOAL = { x: 6, y: 2, theta: 0.4, kappa0: 0, kappa_f: 0 };
const GOAL_COLUMNS = ["x", "y", "theta", "kappa0", "kappa_f"];
const GOAL_SYMBOLS = { x: "x", y: "y", theta: "θ", kappa0: "κ0", kappa_f: "κf" };
const KNOB_PX = 42;                 // heading knob distance from the goal, pixels
const HIT_PX = 12;
const RADIUS_DRAG_PX = 5;           // a shorter drag places an obstacle with the radius field's value
const PLAN_HINTS = {
  goal: "Drag the goal to move it and its knob to turn it; a click elsewhere places it. Arrows: how " +
        "the state moves per unit of each goal component. Shift-click: an obstacle; a click on an " +
        "optimised goal plots its controls.",
  line: "Click to add a point to the reference line; shift-click places an obstacle.",
  obstacle: "Press at an obstacle's centre and drag out its radius (a click uses the radius field).",
};
// The controls plot: one panel per series; `limit` is the limit_violated name the panel shows.
const CONTROL_PANELS = [
  { id: "#ctl-v", title: "speed v", unit: "m/s", colour: "accent", of: (c) => c.v },
  { id: "#ctl-a", title: "acceleration a", unit: "m/s²", colour: "jac-theta", of: (c) => c.a,
    limit: "longitudinal_accel" },
  { id: "#ctl-lat", title: "lateral v²κ", unit: "m/s²", colour: "jac-y",
    of: (c, st) => c.v.map((v, i) => v * v * st.kappa[i]), limit: "lateral_accel" },
  { id: "#ctl-delta", title: "steering δ", unit: "rad", colour: "jac-kappa0", of: (c) => c.delta },
  { id: "#ctl-rate", title: "steering rate δ̇", unit: "rad/s", colour: "jac-kappa_f",
    of: (c) => c.delta_rate, limit: "steering_rate" },
];
const LIMIT_NAMES = { steering_rate: "steering rate", lateral_accel: "lateral acceleration",
                      longitudinal_accel: "longitudinal acceleration" };

const $ = (selector) => document.querySelector(selector);
const $$ = (selector) => [...document.querySelectorAll(selector)];

// ------------------------------------------------------------------------------------------ API

class ApiError extends Error {
  /** A problem document (RFC 9457) or a network failure (status 0). */
  constructor({ status = 0, title = "Error", detail = "", field = null }) {
    super(`${title}: ${detail}`);
    Object.assign(this, { status, title, detail, field });
  }
}

function token() {
  return sessionStorage.getItem(TOKEN_KEY) || "";
}

async function request(path, { method = "GET", body, text = false } = {}) {
  const headers = { Accept: text ? "text/plain" : "application/json" };
  if (token()) headers.Authorization = `Bearer ${token()}`;
  if (body !== undefined) headers["Content-Type"] = "application/json";
  let response;
  try {
    response = await fetch(path, { method, headers, body: body && JSON.stringify(body) });
  } catch (err) {
    throw new ApiError({ title: "Network error", detail: `${method} ${path}: ${err.message}` });
  }
  if (!response.ok) throw await problemOf(response);
  return text ? response.text() : response.json();
}

async function problemOf(response) {
  const raw = await response.text();
  try {
    const p = JSON.parse(raw);
    return new ApiError({ status: response.status, title: p.title ?? response.statusText,
                          detail: p.detail ?? raw, field: p.field ?? null });
  } catch {
    return new ApiError({ status: response.status, title: response.statusText || "Error",
                          detail: raw.slice(0, 300) });
  }
}

const api = {
  model: () => request("/v1/model"),
  openapi: () => request("/openapi.json"),
  generate: (body) => request("/v1/trajectories:generate", { method: "POST", body }),
  optimize: (body) => request("/v1/goals:optimize", { method: "POST", body }),
  metrics: () => request("/metrics", { text: true }),
};

// ------------------------------------------------------------------------------ state and inputs

const state = {
  info: null,                 // GET /v1/model
  goal: { ...START_GOAL },
  vehicle: null,              // {wheelbase, max_steering_angle}
  vehicleDefaults: null,
  single: null,               // {goal, trajectory, timing, sent} of the last answered drag
  lattice: null,              // {goals, trajectories, timing}
  opt: {
    mode: "goal",             // what a click on the plan does: "goal", "line" or "obstacle"
    polyline: [],             // reference line [{x, y}], metres
    circles: [],              // obstacles [{x, y, radius}], metres
    added: [],                // "line" or "circle" per placement, newest last (Undo)
    start: null,              // the seeded fan {goals, trajectories}
    result: null,             // the last POST /v1/goals:optimize answer, see resultOf
    running: false,
  },
  chosen: null,               // null: the controls plot shows the dragged goal; i: candidate i
  jacIndex: null,             // state index of the Jacobian arrows; null = the last state
  bounds: { x0: -1, x1: 11, y0: -7, y1: 7 },
};

function schemaOf(openapi, name) {
  return openapi?.components?.schemas?.[name]?.properties ?? {};
}

function vehicleDefaults(info, openapi) {
  if (info.default_vehicle) return { ...info.default_vehicle };
  const v = schemaOf(openapi, "Vehicle");
  return { wheelbase: v.wheelbase?.default, max_steering_angle: v.max_steering_angle?.default };
}

function setRange(el, min, max) {
  if (min !== undefined) el.min = min;
  if (max !== undefined) el.max = max;
}

function applyModel(info, openapi) {
  const L = info.limits;
  state.info = info;
  for (const k of ["x", "y"]) setRange($(`#goal-${k}`), -L.max_goal_xy_m, L.max_goal_xy_m);
  setRange($("#goal-theta"), -L.max_goal_theta_rad, L.max_goal_theta_rad);
  const domain = domainOf(info);
  for (const k of ["kappa0", "kappa_f"]) {
    setRange($(`#goal-${k}`), -L.max_goal_kappa, L.max_goal_kappa);
    // the slider spans the trained kappa0 range (finer to drag); the box takes the full limit
    const reach = domain ? Math.max(-domain.kappa0[0], domain.kappa0[1]) : L.max_goal_kappa;
    setRange($(`#goal-${k}-range`), -reach, reach);
  }
  $("#refine-steps").replaceChildren(...Array.from({ length: L.max_refine_steps + 1 }, (_, i) =>
    new Option(String(i), String(i))));
  const samples = schemaOf(openapi, "GenerateRequest").num_samples;
  setRange($("#num-samples"), 2, L.max_num_samples);
  $("#num-samples").value = samples?.default ?? 100;
  const v = schemaOf(openapi, "Vehicle");
  setRange($("#vehicle-wheelbase"), 0, v.wheelbase?.maximum);
  setRange($("#vehicle-max_steering_angle"), 0, v.max_steering_angle?.exclusiveMaximum);
  state.vehicleDefaults = vehicleDefaults(info, openapi);
  state.vehicle = { ...state.vehicleDefaults };
  state.bounds = boundsOf(domain);
  applyProfileLimits(L);
  applyOptimizeLimits(L, openapi);
  $("#model").textContent = `${info.model.name} @ ${info.model.version} · ` +
    `${info.architecture?.kind ?? ""} · buckets ${info.batching.bucket_sizes.join("/")}`;
  writeInputs();
  document.body.dataset.ready = "1";
}

/** Speed-profile kinds and value ranges from the model's limits; the card is off without them. */
function applyProfileLimits(L) {
  const kinds = L.speed_profile_kinds ?? [];
  const select = $("#sp-kind");
  select.replaceChildren(...kinds.map((k) => new Option(k, k)));
  if (kinds.includes("trapezoidal")) select.value = "trapezoidal";
  $("#sp-on").disabled = kinds.length === 0;
  if (!kinds.length) $("#sp-on").checked = false;
  for (const el of $$("[data-profile]")) {
    setRange(el, 0, el.dataset.profile === "a_max" ? L.max_accel_mps2 : L.max_speed_mps);
  }
  setRange($("#sp-max_steering_rate"), 0, L.max_steering_rate_rad_s);
  setRange($("#sp-max_lateral_accel"), 0, L.max_lateral_accel_mps2);
  showProfileFields();
}

function applyOptimizeLimits(L, openapi) {
  const O = L.optimize;
  for (const id of ["#opt-seed", "#opt-run"]) $(id).disabled = !O;
  if (!O) {
    $("#cost-info").textContent = "this service does not optimise goals";
    return;
  }
  setRange($("#opt-steps"), 1, O.max_steps);
  setRange($("#opt-step-size"), 0, O.max_step_size);
  for (const el of $$("[data-weight]")) setRange(el, 0, O.max_cost_weight);
  const margin = schemaOf(openapi, "ObstacleCost").margin;
  setRange($("#opt-margin"), 0, margin?.maximum);
}

function domainOf(info) {
  const d = info.trained_domain;
  if (!d) return null;
  const at = (name) => [d.low[d.inputs.indexOf(name)], d.high[d.inputs.indexOf(name)]];
  return { x: at("x"), y: at("y"), theta: at("theta"), kappa0: at("kappa0") };
}

function boundsOf(domain) {
  if (!domain) return { x0: -1, x1: 11, y0: -7, y1: 7 };
  const reach = Math.max(-domain.y[0], domain.y[1]) + 1;
  return { x0: Math.min(-1, domain.x[0] - 1), x1: domain.x[1] + 1, y0: -reach, y1: reach };
}

function round(v, digits = 3) {
  return Number(v.toFixed(digits));
}

function fixed(v, digits) {
  return Number.isFinite(v) ? v.toFixed(digits) : "–";
}

function writeInputs() {
  const editing = document.activeElement;
  for (const el of $$("[data-goal]")) {
    if (el !== editing) el.value = state.goal[el.dataset.goal];
  }
  for (const el of $$("[data-vehicle]")) {
    if (el !== editing && state.vehicle) el.value = state.vehicle[el.dataset.vehicle];
  }
  $("#kappa-max").textContent = state.vehicle ? fixed(kappaMax(state.vehicle), 3) : "–";
}

/** The number typed into `el`, or throws an ApiError-shaped client error naming `field`. */
function numberIn(el, field) {
  const value = el.value.trim() === "" ? NaN : Number(el.value);
  if (!Number.isFinite(value)) {
    throw new ApiError({ title: "Invalid input", detail: `${field}: enter a number`, field });
  }
  return value;
}

function onGoalInput(ev) {
  const key = ev.target.dataset.goal;
  try {
    state.goal[key] = numberIn(ev.target, `goals[0].${key}`);
  } catch (err) {
    return showError(err);
  }
  writeInputs();
  requestPlan();
}

function onVehicleInput(ev) {
  const key = ev.target.dataset.vehicle;
  try {
    state.vehicle[key] = numberIn(ev.target, `vehicle.${key}`);
  } catch (err) {
    return showError(err);
  }
  writeInputs();
  requestPlan();
}

/** tan(max steering angle) / wheelbase, 1/m; NaN for a profile the service would reject. */
function kappaMax(vehicle) {
  const { wheelbase: L, max_steering_angle: delta } = vehicle;
  return L > 0 && delta > 0 && delta < Math.PI / 2 ? Math.tan(delta) / L : NaN;
}

/** The request options the inputs give; `profile`: add the speed profile when it is on. */
function options({ profile = false } = {}) {
  const sp = profile ? speedProfile() : null;
  return {
    num_samples: numberIn($("#num-samples"), "num_samples"),
    refine_steps: Number($("#refine-steps").value),
    vehicle: sp ? { ...state.vehicle, ...sp.limits } : state.vehicle,
    ...(sp ? { speed_profile: sp.speed_profile } : {}),
    timeout_ms: Math.min(REQUEST_TIMEOUT_MS, state.info.limits.max_timeout_ms),
  };
}

function usedBy(el, kind) {
  return el.closest("[data-kinds]").dataset.kinds.split(" ").includes(kind);
}

/** {speed_profile, limits} from the inputs, or null when the profile is off. Empty optional
 *  values are left out, so the service's own defaults and checks apply. */
function speedProfile() {
  if (!$("#sp-on").checked) return null;
  const kind = $("#sp-kind").value;
  const speed_profile = { kind };
  for (const el of $$("[data-profile]")) {
    const key = el.dataset.profile;
    if (!usedBy(el, kind) || (key !== "v0" && el.value.trim() === "")) continue;
    speed_profile[key] = numberIn(el, `speed_profile.${key}`);
  }
  const limits = {};
  for (const el of $$("[data-limit]")) {
    if (el.value.trim() !== "") limits[el.dataset.limit] = numberIn(el, `vehicle.${el.dataset.limit}`);
  }
  return { speed_profile, limits };
}

function showProfileFields() {
  const kind = $("#sp-kind").value;
  for (const el of $$("#sp-fields [data-kinds]")) el.hidden = !usedBy(el, kind);
  $("#sp-fields").classList.toggle("off", !$("#sp-on").checked);
}

// --------------------------------------------------------------------------- planning requests

// One drag request in flight at a time; a change meanwhile sends the newest goal when it returns.
const planner = { inFlight: false, dirty: false };

function requestPlan() {
  if (!state.info) return;
  planner.dirty = true;
  if (!planner.inFlight) runPlans();
}

async function runPlans() {
  planner.inFlight = true;
  while (planner.dirty) {
    planner.dirty = false;
    await planOnce();
  }
  planner.inFlight = false;
}

async function planOnce() {
  const goal = { ...state.goal };
  setStatus("busy", "planning…");
  try {
    const body = { goals: [goal], jacobians: $("#jacobians").checked, ...options({ profile: true }) };
    const res = await api.generate(body);
    state.single = { goal, trajectory: res.trajectories[0], timing: res.timing, sent: body };
    state.chosen = null;
    clearError();
    setStatus("ok", `${res.timing.compute_ms.toFixed(1)} ms`);
  } catch (err) {
    if (state.single) state.single.stale = true;  // drawn faded: it is not the goal shown
    showError(err);
  }
  render();
}

function linspace(a, b, n) {
  return n <= 1 ? [a] : Array.from({ length: n }, (_, i) => a + (b - a) * i / (n - 1));
}

function latticeGoals() {
  const num = (id, field) => numberIn($(id), `lattice.${field}`);
  const x = num("#lat-x", "x");
  const ys = linspace(num("#lat-y0", "y_from"), num("#lat-y1", "y_to"), num("#lat-ny", "y_count"));
  const ts = linspace(num("#lat-t0", "theta_from"), num("#lat-t1", "theta_to"),
                      num("#lat-nt", "theta_count"));
  const { kappa0, kappa_f } = state.goal;
  return ys.flatMap((y) => ts.map((theta) =>
    ({ x, y: round(y, 4), theta: round(theta, 4), kappa0, kappa_f })));
}

async function drawLattice() {
  if (!state.info) return;
  setStatus("busy", "lattice…");
  try {
    const goals = latticeGoals();
    const res = await api.generate({ goals, jacobians: false, ...options() });
    state.lattice = { goals, trajectories: res.trajectories, timing: res.timing };
    const feasible = res.trajectories.filter((t) => t.feasible).length;
    $("#lattice-info").textContent = `${goals.length} goals in one request · ${feasible} feasible` +
      ` · ${res.timing.compute_ms.toFixed(1)} ms`;
    clearError();
    setStatus("ok", `${res.timing.compute_ms.toFixed(1)} ms`);
  } catch (err) {
    showError(err);
  }
  render();
}

function clearLattice() {
  state.lattice = null;
  $("#lattice-info").textContent = "";
  render();
}

// ------------------------------------------------------------------------------ goal selection

// The API returns the improved goals, not every step's goals, so the plan shows each candidate's
// start and end (and their trajectories) joined by a line; the cost plot shows every step.

function setMode(mode) {
  state.opt.mode = mode;
  for (const b of $$("#opt-mode button")) b.setAttribute("aria-pressed", String(b.dataset.mode === mode));
  $("#plan").dataset.mode = mode;
  $("#plan-hint").textContent = PLAN_HINTS[mode];
  render();
}

function place(kind, item) {
  const O = state.info?.limits.optimize;
  const list = kind === "line" ? state.opt.polyline : state.opt.circles;
  const most = kind === "line" ? O?.max_polyline_points : O?.max_obstacles;
  if (most !== undefined && list.length >= most) {
    const field = kind === "line" ? "cost.tracking.polyline" : "cost.obstacles.circles";
    return showError(new ApiError({ title: "Invalid input", field,
                                    detail: `${field}: at most ${most} (the service's limit)` }));
  }
  list.push(item);
  state.opt.added.push(kind);
  render();
}

function undoPlacement() {
  const kind = state.opt.added.pop();
  if (kind === "line") state.opt.polyline.pop();
  if (kind === "circle") state.opt.circles.pop();
  render();
}

function clearPlacements(kind) {
  if (kind === "line") state.opt.polyline = []; else state.opt.circles = [];
  state.opt.added = state.opt.added.filter((k) => k !== kind);
  render();
}

function clearOptimization() {
  Object.assign(state.opt, { start: null, result: null });
  state.chosen = null;
  render();
}

/** The preferred goal: the reference line's last point, heading along its last segment. */
function lineEnd() {
  const line = state.opt.polyline;
  if (!line.length) return null;
  const end = line.at(-1), before = line.at(-2);
  const theta = before ? Math.atan2(end.y - before.y, end.x - before.x) : 0;
  return { x: end.x, y: end.y, theta: round(theta, 4) };
}

/** The request's cost from the drawing and the weights; a term without its drawing is left out. */
function costOf() {
  const weight = (term) => {
    const el = $(`#w-${term}`);
    return numberIn(el, el.dataset.weight);
  };
  const { polyline, circles } = state.opt;
  const cost = { smoothness: { curvature_weight: weight("curvature"),
                               steering_rate_weight: weight("steering_rate") } };
  if (polyline.length >= 2) cost.tracking = { polyline: polyline.map((p) => ({ ...p })), weight: weight("tracking") };
  if (circles.length) {
    cost.obstacles = { circles: circles.map((c) => ({ ...c })), weight: weight("obstacles"),
                       margin: numberIn($("#opt-margin"), "cost.obstacles.margin") };
  }
  const end = lineEnd();
  if (end) cost.preferred_goal = { ...end, weight: weight("preferred_goal") };
  return cost;
}

/** Seed the candidates: the lattice inputs' fan, planned in one generate request. */
async function seedFan() {
  if (!state.info) return false;
  setStatus("busy", "seeding…");
  try {
    const goals = latticeGoals();
    const res = await api.generate({ goals, jacobians: false, ...options() });
    Object.assign(state.opt, { start: { goals, trajectories: res.trajectories }, result: null });
    state.chosen = null;
    state.lattice = null;            // the fan is the same goals: draw them once
    $("#lattice-info").textContent = "";
    $("#cost-info").textContent = `${goals.length} candidate goals seeded; Optimise moves them`;
    clearError();
    setStatus("ok", `${res.timing.compute_ms.toFixed(1)} ms`);
    return true;
  } catch (err) {
    showError(err);
    return false;
  } finally {
    render();
  }
}

/** One POST /v1/goals:optimize from the seeded fan (seeded first if there is none). */
async function optimise() {
  if (!state.info || state.opt.running) return;
  state.opt.running = true;
  $("#opt-run").disabled = true;
  try {
    const cost = costOf();                       // input errors before any request
    const loop = { steps: numberIn($("#opt-steps"), "steps"),
                   step_size: numberIn($("#opt-step-size"), "step_size") };
    if (!state.opt.start && !(await seedFan())) return;
    setStatus("busy", "optimising…");
    const body = { goals: state.opt.start.goals, cost, ...loop, ...options({ profile: true }) };
    const res = await api.optimize(body);
    state.opt.result = resultOf(res, body);
    const best = state.opt.result;
    state.chosen = res.trajectories[best.best]?.controls ? best.best : null;
    clearError();
    setStatus("ok", `${res.elapsed_ms.toFixed(0)} ms`);
  } catch (err) {
    showError(err);
  } finally {
    state.opt.running = false;
    $("#opt-run").disabled = false;
    render();
  }
}

function mean(values) {
  const finite = values.filter(Number.isFinite);
  return finite.length ? finite.reduce((a, b) => a + b, 0) / finite.length : NaN;
}

/** What the page keeps of an OptimizeResponse (cost_history is (steps + 1, n), nulls = no plan). */
function resultOf(res, sent) {
  const history = res.cost_history.map((row) => row.map((v) => (v === null ? NaN : v)));
  return {
    sent, start: sent.goals, goals: res.goals, trajectories: res.trajectories, history,
    meanHistory: history.map(mean), finalCost: res.final_cost.map((v) => (v === null ? NaN : v)),
    best: res.best_index, steps: res.steps, stopped: res.stopped, elapsedMs: res.elapsed_ms,
    compileMs: res.compile_ms,
  };
}

/** The trajectory the controls plot and the violation marker show. */
function chosenPlan() {
  const r = state.opt.result;
  if (state.chosen !== null && r?.trajectories[state.chosen]) {
    const i = state.chosen;
    return { trajectory: r.trajectories[i], sent: r.sent,
             label: `candidate ${i + 1}${i === r.best ? " (lowest cost)" : ""}` };
  }
  return state.single ? { trajectory: state.single.trajectory, sent: state.single.sent,
                          label: "dragged goal" } : null;
}

// ------------------------------------------------------------------------------------- drawing

let palette = {};
let planView = null;          // the transform of the last drawn plan (pointer input uses it)
let frame = 0;

function readPalette() {
  const css = getComputedStyle(document.documentElement);
  const names = ["ink", "muted", "line", "grid", "accent", "feasible", "infeasible", "domain",
                 "goal", "start", "band", "reference", "obstacle", "candidate",
                 ...GOAL_COLUMNS.map((k) => `jac-${k}`)];
  return Object.fromEntries(names.map((n) => [n, css.getPropertyValue(`--${n}`).trim()]));
}

function render() {
  if (!frame) frame = requestAnimationFrame(() => { frame = 0; drawAll(); });
}

function drawAll() {
  drawPlan($("#plan"));
  drawCurvature($("#curvature"));
  drawResult();
  drawJacobianTable();
  drawControls();
  drawCostHistory($("#cost-history"));
}

/** Size the backing store to the CSS box (device pixels) and return a cleared context. */
function prepare(canvas) {
  const dpr = window.devicePixelRatio || 1;
  const w = canvas.clientWidth, h = canvas.clientHeight;
  if (canvas.width !== Math.round(w * dpr) || canvas.height !== Math.round(h * dpr)) {
    canvas.width = Math.round(w * dpr);
    canvas.height = Math.round(h * dpr);
  }
  const ctx = canvas.getContext("2d");
  ctx.setTransform(dpr, 0, 0, dpr, 0, 0);
  ctx.clearRect(0, 0, w, h);
  return { ctx, w, h };
}

function makeView(bounds, w, h, pad = 28) {
  const scale = Math.min((w - 2 * pad) / (bounds.x1 - bounds.x0),
                         (h - 2 * pad) / (bounds.y1 - bounds.y0));
  // anchored at the left (the start), centred vertically: spare width goes ahead of the robot
  const cy = (bounds.y0 + bounds.y1) / 2;
  return {
    scale, w, h,
    toPx: (x, y) => [pad + (x - bounds.x0) * scale, h / 2 - (y - cy) * scale],
    toWorld: (px, py) => [bounds.x0 + (px - pad) / scale, cy - (py - h / 2) / scale],
  };
}

/** The plan's bounds: the trained domain, grown to fit what is drawn (frozen while dragging). */
function fitBounds() {
  const b = { ...boundsOf(state.info && domainOf(state.info)) };
  const grow = (x, y) => {
    b.x0 = Math.min(b.x0, x - 0.5); b.x1 = Math.max(b.x1, x + 0.5);
    b.y0 = Math.min(b.y0, y - 0.5); b.y1 = Math.max(b.y1, y + 0.5);
  };
  grow(state.goal.x, state.goal.y);
  for (const t of [...allTrajectories(), ...(state.opt.start?.trajectories ?? [])]) {
    const st = t.states;
    if (st) st.x.forEach((x, i) => grow(x, st.y[i]));
  }
  for (const p of state.opt.polyline) grow(p.x, p.y);
  for (const c of state.opt.circles) {
    grow(c.x - c.radius, c.y - c.radius);
    grow(c.x + c.radius, c.y + c.radius);
  }
  return b;
}

/** Trajectories the plan and the curvature plot draw (the seeded fan only on the plan). */
function allTrajectories() {
  return [...(state.lattice?.trajectories ?? []), ...(state.opt.result?.trajectories ?? []),
          ...(state.single ? [state.single.trajectory] : [])];
}

/** The smallest 1, 2 or 5 x 10^k with at least `minPx` pixels between ticks. */
function niceStep(pixelsPerUnit, minPx) {
  const raw = minPx / pixelsPerUnit;
  const decade = 10 ** Math.floor(Math.log10(raw));
  return [1, 2, 5, 10].map((m) => m * decade).find((step) => step >= raw);
}

/** Multiples of `step` in [lo, hi] (at most 200: typed-in extremes must not hang the page). */
function ticks(lo, hi, step) {
  const first = Math.ceil(lo / step);
  const count = Math.min(200, Math.floor(hi / step) - first + 1);
  return Number.isFinite(count) ? Array.from({ length: Math.max(0, count) }, (_, i) => (first + i) * step) : [];
}

function drawPlan(canvas) {
  const { ctx, w, h } = prepare(canvas);
  if (!drag) state.bounds = fitBounds();
  const view = makeView(state.bounds, w, h);
  planView = view;
  drawGrid(ctx, view);
  drawDomain(ctx, view);
  drawScenario(ctx, view);
  let lattice = 0;
  for (const t of state.lattice?.trajectories ?? []) {
    if (drawPath(ctx, view, t, { width: 1.6, alpha: 0.6 })) lattice += 1;
  }
  for (const g of state.lattice?.goals ?? []) drawPose(ctx, view, g, { r: 2.5, len: 10 });
  const candidates = drawCandidates(ctx, view);
  // While the scenario is edited, or a candidate is chosen, the dragged goal steps back.
  const dim = state.opt.mode !== "goal" || state.chosen !== null;
  const single = state.single;
  const alpha = single?.stale || dim ? 0.3 : 1;
  const drawn = single && drawPath(ctx, view, single.trajectory, { width: dim ? 2 : 3, alpha }) ? 1 : 0;
  const violation = drawViolation(ctx, view, chosenPlan()?.trajectory);
  drawStart(ctx, view);
  ctx.save();
  ctx.globalAlpha = dim ? 0.45 : 1;
  drawGoal(ctx, view, state.goal);
  ctx.restore();
  if (!dim && state.single?.trajectory.jacobians) drawJacobianArrows(ctx, view, state.single.trajectory);
  canvas.dataset.drawn = String(drawn);
  canvas.dataset.latticeDrawn = String(lattice);
  // where the world origin is (CSS pixels) and pixels per metre: lets a test click at (x, y)
  canvas.dataset.origin = view.toPx(0, 0).map((v) => v.toFixed(2)).join(",");
  canvas.dataset.scale = view.scale.toFixed(4);
  canvas.dataset.polyline = String(state.opt.polyline.length);
  canvas.dataset.obstacles = String(state.opt.circles.length);
  canvas.dataset.candidates = String(candidates);
  canvas.dataset.violation = violation === null ? "" : String(round(violation, 3));
}

/** Obstacles (inflated by the margin, dashed), the one being dragged out, the reference line. */
function drawScenario(ctx, view) {
  const margin = Number($("#opt-margin").value);
  const circles = [...state.opt.circles, ...(drag?.mode === "circle" ? [drag.circle] : [])];
  for (const c of circles) {
    const [px, py] = view.toPx(c.x, c.y);
    ctx.save();
    ctx.fillStyle = palette.obstacle;
    ctx.strokeStyle = palette.obstacle;
    ctx.globalAlpha = 0.28;
    ctx.beginPath();
    ctx.arc(px, py, c.radius * view.scale, 0, 2 * Math.PI);
    ctx.fill();
    ctx.globalAlpha = 0.9;
    ctx.lineWidth = 1.5;
    ctx.stroke();
    if (margin > 0) {
      ctx.setLineDash([4, 4]);
      ctx.globalAlpha = 0.6;
      ctx.lineWidth = 1;
      ctx.beginPath();
      ctx.arc(px, py, (c.radius + margin) * view.scale, 0, 2 * Math.PI);
      ctx.stroke();
    }
    ctx.restore();
  }
  const line = state.opt.polyline.map((p) => view.toPx(p.x, p.y));
  ctx.save();
  ctx.strokeStyle = palette.reference;
  ctx.fillStyle = palette.reference;
  ctx.lineWidth = 2.5;
  ctx.lineJoin = "round";
  ctx.setLineDash([10, 6]);
  ctx.beginPath();
  line.forEach(([px, py], i) => (i === 0 ? ctx.moveTo(px, py) : ctx.lineTo(px, py)));
  ctx.stroke();
  for (const [px, py] of line) {
    ctx.beginPath();
    ctx.arc(px, py, 4, 0, 2 * Math.PI);
    ctx.fill();
  }
  ctx.restore();
  const end = lineEnd();
  if (end && state.opt.polyline.length >= 2) {
    drawPose(ctx, view, end, { r: 0, len: 22, color: palette.reference });
  }
}

/** The seeded fan (faded, hollow goals) and the optimised goals joined to where they started;
 *  returns how many optimised trajectories it drew. */
function drawCandidates(ctx, view) {
  const { start, result } = state.opt;
  for (const t of start?.trajectories ?? []) {
    drawPath(ctx, view, t, { width: 1.2, alpha: result ? 0.16 : 0.5 });
  }
  for (const g of start?.goals ?? []) drawRing(ctx, view, g, { r: 3.5, color: palette.muted });
  if (!result) return 0;
  let drawn = 0;
  result.trajectories.forEach((t, i) => {
    if (i !== result.best && drawPath(ctx, view, t, { width: 1.6, alpha: 0.75 })) drawn += 1;
  });
  const best = result.trajectories[result.best];
  if (best && drawPath(ctx, view, best, { width: 3.5, alpha: 1 })) drawn += 1;
  ctx.save();
  ctx.setLineDash([3, 3]);
  result.goals.forEach((g, i) => {
    const from = result.start[i];
    if (from) line(ctx, view.toPx(from.x, from.y), view.toPx(g.x, g.y), palette.muted);
  });
  ctx.restore();
  result.goals.forEach((g, i) => {
    const best = i === result.best;
    drawPose(ctx, view, g, { r: best ? 5 : 3, len: best ? 18 : 11, color: palette.candidate });
    if (i === state.chosen) drawRing(ctx, view, g, { r: 9, color: palette.candidate });
  });
  return drawn;
}

function drawRing(ctx, view, pose, { r, color }) {
  const [px, py] = view.toPx(pose.x, pose.y);
  ctx.save();
  ctx.strokeStyle = color;
  ctx.lineWidth = 1.5;
  ctx.beginPath();
  ctx.arc(px, py, r, 0, 2 * Math.PI);
  ctx.stroke();
  ctx.restore();
}

/** `states` linearly interpolated at arc length `s` ({x, y, i}: i the index just after s). */
function atArcLength(states, s) {
  const i = Math.max(1, states.s.findIndex((v) => v >= s));
  if (states.s.at(-1) < s) return { x: states.x.at(-1), y: states.y.at(-1), i: states.s.length - 1 };
  const s0 = states.s[i - 1], s1 = states.s[i];
  const f = s1 > s0 ? (s - s0) / (s1 - s0) : 0;
  return { x: states.x[i - 1] + f * (states.x[i] - states.x[i - 1]),
           y: states.y[i - 1] + f * (states.y[i] - states.y[i - 1]), i };
}

/** The first violated dynamic limit of `trajectory`, marked; returns its arc length or null. */
function drawViolation(ctx, view, trajectory) {
  const s = trajectory?.violation_arc_length;
  if (!trajectory?.limit_violated || !Number.isFinite(s) || !trajectory.states) return null;
  const at = atArcLength(trajectory.states, s);
  const [px, py] = view.toPx(at.x, at.y);
  ctx.save();
  ctx.strokeStyle = palette.infeasible;
  ctx.fillStyle = palette.infeasible;
  ctx.lineWidth = 2.5;
  ctx.beginPath();
  ctx.arc(px, py, 8, 0, 2 * Math.PI);
  ctx.stroke();
  ctx.font = "600 12px system-ui, sans-serif";
  const text = `${LIMIT_NAMES[trajectory.limit_violated] ?? trajectory.limit_violated} limit at s = ${s.toFixed(2)} m`;
  const tw = ctx.measureText(text).width;
  const tx = Math.min(px + 12, view.w - tw - 6), ty = py - 12 < 14 ? py + 22 : py - 12;
  ctx.fillStyle = "rgba(255, 255, 255, 0.85)";
  ctx.fillRect(tx - 3, ty - 12, tw + 6, 16);
  ctx.fillStyle = palette.infeasible;
  ctx.fillText(text, tx, ty);
  ctx.restore();
  return s;
}

function drawGrid(ctx, view) {
  const step = niceStep(view.scale, 40);
  const [x0, y1] = view.toWorld(0, 0), [x1, y0] = view.toWorld(view.w, view.h);
  ctx.lineWidth = 1;
  ctx.font = "11px system-ui, sans-serif";
  ctx.fillStyle = palette.muted;
  for (const x of ticks(x0, x1, step)) {
    const [px] = view.toPx(x, 0);
    line(ctx, [px, 0], [px, view.h], Math.abs(x) < 1e-9 ? palette.line : palette.grid);
    ctx.fillText(`${round(x, 1)}`, px + 3, view.h - 6);
  }
  for (const y of ticks(y0, y1, step)) {
    const [, py] = view.toPx(0, y);
    line(ctx, [0, py], [view.w, py], Math.abs(y) < 1e-9 ? palette.line : palette.grid);
    ctx.fillText(`${round(y, 1)}`, 4, py - 3);
  }
  ctx.fillText("x (m) →", view.w - 52, view.h - 18);
  ctx.fillText("↑ y (m)", 4, 14);
}

function line(ctx, a, b, color, width = 1) {
  ctx.strokeStyle = color;
  ctx.lineWidth = width;
  ctx.beginPath();
  ctx.moveTo(a[0], a[1]);
  ctx.lineTo(b[0], b[1]);
  ctx.stroke();
}

function drawDomain(ctx, view) {
  const d = state.info && domainOf(state.info);
  if (!d) return;
  const [ax, ay] = view.toPx(d.x[0], d.y[1]), [bx, by] = view.toPx(d.x[1], d.y[0]);
  ctx.save();
  ctx.setLineDash([6, 5]);
  ctx.strokeStyle = palette.domain;
  ctx.lineWidth = 1.2;
  ctx.strokeRect(ax, ay, bx - ax, by - ay);
  ctx.restore();
}

function drawPath(ctx, view, trajectory, { width, alpha = 1 }) {
  const st = trajectory.states;
  if (!st || st.x.length === 0) return false;
  ctx.save();
  ctx.globalAlpha = alpha;
  ctx.strokeStyle = trajectory.feasible ? palette.feasible : palette.infeasible;
  ctx.lineWidth = width;
  ctx.lineJoin = "round";
  ctx.beginPath();
  st.x.forEach((x, i) => {
    const [px, py] = view.toPx(x, st.y[i]);
    if (i === 0) ctx.moveTo(px, py); else ctx.lineTo(px, py);
  });
  ctx.stroke();
  ctx.restore();
  return true;
}

function drawPose(ctx, view, pose, { r, len, color = palette.muted }) {
  const [px, py] = view.toPx(pose.x, pose.y);
  line(ctx, [px, py], [px + len * Math.cos(pose.theta), py - len * Math.sin(pose.theta)], color);
  ctx.fillStyle = color;
  ctx.beginPath();
  ctx.arc(px, py, r, 0, 2 * Math.PI);
  ctx.fill();
}

function drawStart(ctx, view) {
  const [px, py] = view.toPx(0, 0);
  ctx.fillStyle = palette.start;
  ctx.beginPath();
  ctx.moveTo(px + 12, py);
  ctx.lineTo(px - 7, py - 7);
  ctx.lineTo(px - 3, py);
  ctx.lineTo(px - 7, py + 7);
  ctx.closePath();
  ctx.fill();
}

function knobOf(view, goal) {
  const [px, py] = view.toPx(goal.x, goal.y);
  return [px + KNOB_PX * Math.cos(goal.theta), py - KNOB_PX * Math.sin(goal.theta)];
}

function drawGoal(ctx, view, goal) {
  const [px, py] = view.toPx(goal.x, goal.y);
  const knob = knobOf(view, goal);
  line(ctx, [px, py], knob, palette.goal, 2);
  ctx.fillStyle = palette.goal;
  ctx.beginPath();
  ctx.arc(px, py, 7, 0, 2 * Math.PI);
  ctx.fill();
  ctx.fillStyle = "#fff";
  ctx.lineWidth = 2;
  ctx.beginPath();
  ctx.arc(knob[0], knob[1], 5, 0, 2 * Math.PI);
  ctx.fill();
  ctx.stroke();
}

function jacobianAt(trajectory) {
  const states = trajectory.jacobians?.states;
  if (!states?.length) return null;
  const i = state.jacIndex === null ? states.length - 1 : Math.min(state.jacIndex, states.length - 1);
  return { index: i, jac: states[i], x: trajectory.states.x[i], y: trajectory.states.y[i] };
}

/** Arrows from the state: d(x, y)/d(goal component), one unit of each component, in metres. */
function drawJacobianArrows(ctx, view, trajectory) {
  const at = jacobianAt(trajectory);
  if (!at) return;
  const from = view.toPx(at.x, at.y);
  ctx.font = "11px system-ui, sans-serif";
  GOAL_COLUMNS.forEach((name, j) => {
    const to = view.toPx(at.x + at.jac[0][j], at.y + at.jac[1][j]);
    arrow(ctx, from, to, palette[`jac-${name}`]);
    const [dx, dy] = sub(to, from), len = Math.hypot(dx, dy);
    if (len > 16) {
      ctx.fillStyle = palette[`jac-${name}`];
      ctx.fillText(GOAL_SYMBOLS[name], to[0] + 8 * dx / len - 4, to[1] + 8 * dy / len + 4);
    }
  });
}

function arrow(ctx, from, to, color) {
  const dx = to[0] - from[0], dy = to[1] - from[1], len = Math.hypot(dx, dy);
  if (len < 2) {
    ctx.fillStyle = color;
    ctx.beginPath();
    ctx.arc(from[0], from[1], 2.5, 0, 2 * Math.PI);
    ctx.fill();
    return;
  }
  line(ctx, from, to, color, 2);
  const head = Math.min(9, len / 2), a = Math.atan2(dy, dx);
  ctx.fillStyle = color;
  ctx.beginPath();
  ctx.moveTo(to[0], to[1]);
  ctx.lineTo(to[0] - head * Math.cos(a - 0.4), to[1] - head * Math.sin(a - 0.4));
  ctx.lineTo(to[0] - head * Math.cos(a + 0.4), to[1] - head * Math.sin(a + 0.4));
  ctx.closePath();
  ctx.fill();
}

function drawCurvature(canvas) {
  const { ctx, w, h } = prepare(canvas);
  const m = { l: 48, r: 14, t: 10, b: 26 };
  const kmax = state.vehicle ? kappaMax(state.vehicle) : NaN;   // NaN: no band (bad profile)
  const paths = allTrajectories().filter((t) => t.states?.s.length);
  const finite = (values) => values.filter(Number.isFinite);
  const sMax = Math.max(1, ...finite(paths.map((t) => t.states.s.at(-1))));
  const peaks = paths.map((t) => 1.1 * Math.max(...finite(t.states.kappa.map(Math.abs))));
  const kAbs = Math.max(0.2, ...finite([kmax * 1.3, ...peaks]));
  const px = (s) => m.l + (s / sMax) * (w - m.l - m.r);
  const py = (k) => m.t + (1 - (k + kAbs) / (2 * kAbs)) * (h - m.t - m.b);
  if (Number.isFinite(kmax)) {
    ctx.fillStyle = palette.band;
    ctx.fillRect(m.l, py(kmax), w - m.l - m.r, py(-kmax) - py(kmax));
  }
  ctx.font = "11px system-ui, sans-serif";
  ctx.fillStyle = palette.muted;
  const kStep = niceStep((h - m.t - m.b) / (2 * kAbs), 28);
  for (const k of ticks(-kAbs, kAbs, kStep)) {
    line(ctx, [m.l, py(k)], [w - m.r, py(k)], Math.abs(k) < 1e-9 ? palette.line : palette.grid);
    ctx.fillText(`${round(k, 2)}`, 6, py(k) + 4);
  }
  const sStep = niceStep((w - m.l - m.r) / sMax, 50);
  for (const s of ticks(0, sMax, sStep)) ctx.fillText(`${round(s, 1)}`, px(s) - 4, h - 8);
  ctx.fillText("s (m)", w - m.r - 28, h - 8);
  if (Number.isFinite(kmax)) {
    ctx.save();
    ctx.setLineDash([5, 4]);
    for (const k of [kmax, -kmax]) line(ctx, [m.l, py(k)], [w - m.r, py(k)], palette.feasible);
    ctx.restore();
    ctx.fillText(`±κmax ${kmax.toFixed(2)} 1/m`, w - m.r - 110, py(kmax) - 4);
  }
  for (const t of paths) {
    const single = t === state.single?.trajectory;
    ctx.save();
    ctx.globalAlpha = single ? 1 : 0.45;
    ctx.strokeStyle = t.feasible ? palette.feasible : palette.infeasible;
    ctx.lineWidth = single ? 2.5 : 1.2;
    ctx.beginPath();
    t.states.s.forEach((s, i) => {
      if (i === 0) ctx.moveTo(px(s), py(t.states.kappa[i])); else ctx.lineTo(px(s), py(t.states.kappa[i]));
    });
    ctx.stroke();
    ctx.restore();
  }
}

function yesNo(el, value) {
  el.textContent = value ? "yes" : "no";
  el.className = value ? "yes" : "no";
}

function drawResult() {
  const t = state.single?.trajectory;
  if (!t) return;
  yesNo($("#r-feasible"), t.feasible);
  if (t.states) {
    const peak = Math.max(...t.states.kappa.map(Math.abs));
    $("#r-feasible").textContent += `  (max |κ| ${peak.toFixed(2)} vs ${fixed(kappaMax(state.vehicle), 2)})`;
  }
  yesNo($("#r-converged"), t.converged);
  yesNo($("#r-in-domain"), t.in_domain);
  const e = t.endpoint_error;
  $("#r-error").textContent = `Δx ${(e.x * 1e3).toFixed(1)} mm · Δy ${(e.y * 1e3).toFixed(1)} mm` +
    ` · Δθ ${(e.theta * 1e3).toFixed(1)} mrad`;
  $("#r-length").textContent = `${t.params.arc_length.toFixed(3)} m`;
  $("#r-profile").className = t.profile_feasible === false ? "no" : "";
  $("#r-profile").textContent = profileVerdict(t);
  const tm = state.single.timing;
  $("#r-timing").textContent = `${tm.compute_ms.toFixed(2)} ms compute · ${tm.queue_ms.toFixed(2)} ms ` +
    `queue · batch of ${tm.batch_rows} row${tm.batch_rows === 1 ? "" : "s"}`;
}

function profileVerdict(t) {
  if (t.profile_feasible === null || t.profile_feasible === undefined) return "–";
  if (t.profile_feasible) return "within the limits";
  const what = LIMIT_NAMES[t.limit_violated] ?? t.limit_violated;
  return `${what} exceeded at s = ${fixed(t.violation_arc_length, 2)} m`;
}

/** The chosen trajectory's controls, one small panel per series, against s or t. */
function drawControls() {
  const plan = chosenPlan();
  const t = plan?.trajectory;
  const c = t?.controls, st = t?.states;
  const card = $("#controls-card");
  const byTime = $("#ctl-axis").value === "t";
  if (!c || !st) {
    for (const panel of CONTROL_PANELS) drawStrip($(panel.id), { ...panel, xs: [], ys: [] });
    card.dataset.drawn = "0";
    $("#ctl-info").textContent = t ? `${plan.label}: no controls (enable a speed profile)`
      : "enable a speed profile to see the controls";
    return;
  }
  const xs = byTime ? c.t : st.s;
  const sv = t.limit_violated ? t.violation_arc_length : null;
  const vx = sv === null ? null : (byTime ? timeAt(st.s, c.t, sv) : sv);
  const sent = plan.sent ?? {};
  const vehicle = sent.vehicle ?? {};
  const bounds = {
    "#ctl-a": sent.speed_profile?.kind === "linear" ? sent.speed_profile.a_max : undefined,
    "#ctl-lat": vehicle.max_lateral_accel,
    "#ctl-delta": vehicle.max_steering_angle,
    "#ctl-rate": vehicle.max_steering_rate,
  };
  for (const panel of CONTROL_PANELS) {
    drawStrip($(panel.id), { ...panel, xs, ys: panel.of(c, st), limit: bounds[panel.id], vx,
                             violated: panel.limit !== undefined && panel.limit === t.limit_violated,
                             xLabel: byTime ? "t (s)" : "s (m)" });
  }
  card.dataset.drawn = "1";
  card.dataset.violation = t.limit_violated ?? "";
  const kind = sent.speed_profile?.kind ?? "";
  $("#ctl-info").textContent = `${plan.label} · ${kind} profile · ${fixed(c.t.at(-1), 2)} s to the goal · ` +
    profileVerdict(t);
}

/** The time at arc length s (linear between states). */
function timeAt(ss, ts, s) {
  const i = Math.max(1, ss.findIndex((v) => v >= s));
  if (ss.at(-1) < s) return ts.at(-1);
  const f = ss[i] > ss[i - 1] ? (s - ss[i - 1]) / (ss[i] - ss[i - 1]) : 0;
  return ts[i - 1] + f * (ts[i] - ts[i - 1]);
}

/** One small series plot; `limit` draws a ±band (off scale: named only), `vx` the violation. */
function drawStrip(canvas, { xs, ys, colour, title, unit, limit, vx = null, violated = false,
                             xLabel = "" }) {
  const { ctx, w, h } = prepare(canvas);
  const m = { l: 40, r: 8, t: 20, b: 20 };
  ctx.font = "11px system-ui, sans-serif";
  ctx.fillStyle = palette.ink;
  ctx.fillText(`${title} (${unit})`, m.l, 12);
  const values = ys.filter(Number.isFinite);
  if (!values.length) {
    line(ctx, [m.l, h - m.b], [w - m.r, h - m.b], palette.line);
    return;
  }
  const peak = Math.max(...values.map(Math.abs), 1e-6);
  const showLimit = Number.isFinite(limit) && limit <= 3 * peak;
  const lo0 = Math.min(0, ...values, ...(showLimit ? [-limit] : []));
  const hi0 = Math.max(0, ...values, ...(showLimit ? [limit] : []));
  const pad = 0.08 * (hi0 - lo0 || 1);
  const lo = lo0 < 0 ? lo0 - pad : 0, hi = hi0 + pad;
  const x1 = Math.max(...xs.filter(Number.isFinite), 1e-6);
  const px = (x) => m.l + (x / x1) * (w - m.l - m.r);
  const py = (y) => m.t + (1 - (y - lo) / (hi - lo)) * (h - m.t - m.b);
  if (showLimit) {
    ctx.fillStyle = palette.band;
    const top = py(Math.min(limit, hi)), bottom = py(Math.max(-limit, lo));
    ctx.fillRect(m.l, top, w - m.l - m.r, bottom - top);
  }
  ctx.fillStyle = palette.muted;
  const step = niceStep((h - m.t - m.b) / (hi - lo), 22);
  for (const y of ticks(lo, hi, step)) {
    line(ctx, [m.l, py(y)], [w - m.r, py(y)], Math.abs(y) < 1e-9 ? palette.line : palette.grid);
    ctx.fillText(`${round(y, 2)}`, 2, py(y) + 4);
  }
  xAxis(ctx, ticks(0, x1, niceStep((w - m.l - m.r) / x1, 40)), px, { label: xLabel, right: w - m.r, y: h - 6 });
  if (Number.isFinite(limit)) {
    const note = showLimit ? `±${round(limit, 2)}` : `limit ±${round(limit, 2)} off scale`;
    const room = w - m.r - m.l - ctx.measureText(`${title} (${unit})`).width - 8;
    if (ctx.measureText(note).width <= room) ctx.fillText(note, w - m.r - ctx.measureText(note).width, 12);
    if (showLimit) {
      ctx.save();
      ctx.setLineDash([5, 4]);
      for (const y of [limit, -limit]) if (y >= lo && y <= hi) line(ctx, [m.l, py(y)], [w - m.r, py(y)], palette.feasible);
      ctx.restore();
    }
  }
  if (vx !== null && Number.isFinite(vx)) {
    ctx.save();
    ctx.setLineDash([3, 3]);
    line(ctx, [px(vx), m.t], [px(vx), h - m.b], palette.infeasible, violated ? 2 : 1);
    ctx.restore();
  }
  ctx.save();
  ctx.strokeStyle = palette[colour];
  ctx.lineWidth = 2;
  ctx.lineJoin = "round";
  ctx.beginPath();
  let started = false;
  ys.forEach((y, i) => {
    if (!Number.isFinite(y) || !Number.isFinite(xs[i])) return;
    if (started) ctx.lineTo(px(xs[i]), py(y)); else ctx.moveTo(px(xs[i]), py(y));
    started = true;
  });
  ctx.stroke();
  ctx.restore();
  if (violated && vx !== null) {
    const i = Math.min(ys.length - 1, Math.max(0, xs.findIndex((x) => x >= vx)));
    ctx.fillStyle = palette.infeasible;
    ctx.beginPath();
    ctx.arc(px(xs[i]), py(ys[i]), 4.5, 0, 2 * Math.PI);
    ctx.fill();
  }
}

/** Tick labels along the bottom, the axis label right-aligned; a tick label that would run into
 *  the axis label is left out. */
function xAxis(ctx, values, px, { label, right, y }) {
  const labelX = right - ctx.measureText(label).width;
  for (const v of values) {
    const text = `${round(v, 1)}`, x = px(v) - ctx.measureText(text).width / 2;
    if (x + ctx.measureText(text).width < labelX - 6) ctx.fillText(text, Math.max(0, x), y);
  }
  ctx.fillText(label, labelX, y);
}

/** Cost per gradient step: each candidate (thin), the lowest-cost one, the mean (bold). */
function drawCostHistory(canvas) {
  const { ctx, w, h } = prepare(canvas);
  const r = state.opt.result;
  const m = { l: 44, r: 10, t: 12, b: 22 };
  if (!r) {
    line(ctx, [m.l, h - m.b], [w - m.r, h - m.b], palette.line);
    canvas.dataset.drawn = "0";
    return;
  }
  const k = r.history.length - 1;
  const top = 1.05 * Math.max(1e-6, ...r.history.flat().filter(Number.isFinite));
  const px = (i) => m.l + (k ? i / k : 0) * (w - m.l - m.r);
  const py = (v) => m.t + (1 - Math.min(v, top) / top) * (h - m.t - m.b);
  ctx.font = "11px system-ui, sans-serif";
  ctx.fillStyle = palette.muted;
  for (const v of ticks(0, top, niceStep((h - m.t - m.b) / top, 24))) {
    line(ctx, [m.l, py(v)], [w - m.r, py(v)], v === 0 ? palette.line : palette.grid);
    ctx.fillText(`${round(v, 2)}`, 4, py(v) + 4);
  }
  xAxis(ctx, ticks(0, k, Math.max(1, niceStep((w - m.l - m.r) / Math.max(k, 1), 36))), px,
        { label: "step", right: w - m.r, y: h - 6 });
  const series = (values, colour, width, alpha) => {
    ctx.save();
    ctx.globalAlpha = alpha;
    ctx.strokeStyle = colour;
    ctx.lineWidth = width;
    ctx.beginPath();
    let on = false;
    values.forEach((v, i) => {
      if (!Number.isFinite(v)) { on = false; return; }
      if (on) ctx.lineTo(px(i), py(v)); else ctx.moveTo(px(i), py(v));
      on = true;
    });
    ctx.stroke();
    ctx.restore();
  };
  const n = r.history[0]?.length ?? 0;
  for (let j = 0; j < n; j += 1) {
    if (j !== r.best) series(r.history.map((row) => row[j]), palette.muted, 1, 0.3);
  }
  series(r.history.map((row) => row[r.best]), palette.candidate, 1.5, 1);
  series(r.meanHistory, palette.accent, 2.5, 1);
  const first = r.meanHistory[0], final = mean(r.finalCost);
  ctx.fillStyle = palette.accent;
  ctx.beginPath();
  ctx.arc(px(k), py(final), 4, 0, 2 * Math.PI);
  ctx.fill();
  const label = `mean ${fixed(first, 3)} → ${fixed(final, 3)}`;
  ctx.fillText(label, w - m.r - ctx.measureText(label).width, m.t + 10);
  canvas.dataset.drawn = "1";
  canvas.dataset.steps = String(r.steps);
  canvas.dataset.costFirst = String(first);
  canvas.dataset.costFinal = String(final);
  const stopped = r.stopped === "steps" ? "" : ` (stopped: ${r.stopped.replace("_", " ")})`;
  $("#cost-info").textContent = `${n} candidates · ${r.steps} steps${stopped} in ` +
    `${r.elapsedMs.toFixed(0)} ms${r.compileMs ? ` + ${r.compileMs.toFixed(0)} ms compile` : ""} · ` +
    `lowest: candidate ${r.best + 1}, ${fixed(r.finalCost[r.best], 3)}. Bold: mean; dark: lowest; ` +
    `dot: mean of each goal's best iterate.`;
}

function drawJacobianTable() {
  const t = state.single?.trajectory;
  const at = t && jacobianAt(t);
  const slider = $("#jac-state");
  if (!at) {
    $("#jac-table tbody").replaceChildren(row(["–", "", ""]));
    return;
  }
  slider.max = String(t.jacobians.states.length - 1);
  slider.value = String(at.index);
  $("#jac-table tbody").replaceChildren(...GOAL_COLUMNS.map((name, j) => {
    const tr = row([name, at.jac[0][j].toFixed(3), at.jac[1][j].toFixed(3)]);
    const swatch = document.createElement("i");
    swatch.style.background = palette[`jac-${name}`];
    tr.firstChild.prepend(swatch);
    return tr;
  }));
}

function row(cells) {
  const tr = document.createElement("tr");
  for (const text of cells) {
    const td = document.createElement("td");
    td.textContent = text;
    tr.append(td);
  }
  return tr;
}

function drawSpark(canvas, values) {
  const { ctx, w, h } = prepare(canvas);
  line(ctx, [0, h - 1], [w, h - 1], palette.line);
  if (values.length < 2) return;
  const top = Math.max(1, ...values);
  ctx.strokeStyle = palette.goal;
  ctx.lineWidth = 1.5;
  ctx.beginPath();
  values.forEach((v, i) => {
    const x = (i / (SPARK_POINTS - 1)) * w, y = h - 2 - (v / top) * (h - 4);
    if (i === 0) ctx.moveTo(x, y); else ctx.lineTo(x, y);
  });
  ctx.stroke();
}

// --------------------------------------------------------------------------- pointer interaction

// null, {mode: "move", offset: [dx, dy]}, {mode: "turn"} or {mode: "circle", at, circle}
let drag = null;

function canvasPoint(ev) {
  const r = ev.currentTarget.getBoundingClientRect();
  return [Math.min(Math.max(ev.clientX - r.left, 0), r.width),
          Math.min(Math.max(ev.clientY - r.top, 0), r.height)];
}

function hitTest(p) {
  if (!planView) return null;
  const goal = planView.toPx(state.goal.x, state.goal.y);
  if (Math.hypot(...sub(p, knobOf(planView, state.goal))) <= HIT_PX) return "turn";
  if (Math.hypot(...sub(p, goal)) <= HIT_PX) return "move";
  return null;
}

function sub(a, b) {
  return [a[0] - b[0], a[1] - b[1]];
}

/** The optimised goal under the pointer (its index), or null. */
function candidateAt(p) {
  const goals = state.opt.result?.goals ?? [];
  let best = null, bestD = HIT_PX;
  goals.forEach((g, i) => {
    const d = Math.hypot(...sub(p, planView.toPx(g.x, g.y)));
    if (d <= bestD) [best, bestD] = [i, d];
  });
  return best;
}

function onPointerDown(ev) {
  if (!planView) return;
  const p = canvasPoint(ev);
  const mode = ev.shiftKey ? "obstacle" : state.opt.mode;
  if (mode === "line") {
    const [x, y] = planView.toWorld(...p);
    return place("line", { x: round(x, 2), y: round(y, 2) });
  }
  if (mode === "obstacle") {
    const [x, y] = planView.toWorld(...p);
    const radius = Number($("#opt-radius").value);
    drag = { mode: "circle", at: p, circle: { x: round(x, 2), y: round(y, 2), radius: radius > 0 ? radius : 0.5 } };
    ev.currentTarget.setPointerCapture(ev.pointerId);
    return render();
  }
  const candidate = candidateAt(p);
  if (candidate !== null && !hitTest(p)) {
    state.chosen = candidate;
    return render();
  }
  const hit = hitTest(p);
  const goal = planView.toPx(state.goal.x, state.goal.y);
  drag = hit === "turn" ? { mode: "turn" } : { mode: "move", offset: hit ? sub(goal, p) : [0, 0] };
  ev.currentTarget.setPointerCapture(ev.pointerId);
  if (!hit) dragTo(p);
}

function onPointerMove(ev) {
  const p = canvasPoint(ev);
  if (drag?.mode === "circle") {
    const px = Math.hypot(...sub(p, drag.at));
    if (px >= RADIUS_DRAG_PX) drag.circle.radius = round(px / planView.scale, 2);
    return render();
  }
  if (!drag) {
    const hit = state.opt.mode === "goal" ? hitTest(p) : null;
    ev.currentTarget.classList.toggle("grab", hit === "move");
    ev.currentTarget.classList.toggle("turn", hit === "turn");
    return;
  }
  dragTo(p);
}

function dragTo(p) {
  if (drag.mode === "turn") {
    const [gx, gy] = planView.toPx(state.goal.x, state.goal.y);
    state.goal.theta = round(Math.atan2(-(p[1] - gy), p[0] - gx));
  } else {
    const [x, y] = planView.toWorld(p[0] + drag.offset[0], p[1] + drag.offset[1]);
    Object.assign(state.goal, { x: round(x, 2), y: round(y, 2) });
  }
  writeInputs();
  requestPlan();
  render();
}

function onPointerUp() {
  const placed = drag?.mode === "circle" ? drag.circle : null;
  drag = null;
  if (placed) place("circle", placed); else render();
}

// ------------------------------------------------------------------------------------- metrics

const metrics = { history: [], rates: [] };

/** Prometheus text format -> [{name, labels, value}] (comments and blank lines skipped). */
function parseMetrics(text) {
  const samples = [];
  for (const raw of text.split("\n")) {
    const m = raw.match(/^([A-Za-z_:][\w:]*)(?:\{(.*)\})?\s+(\S+)/);
    if (!m) continue;
    const labels = {};
    for (const [, k, v] of (m[2] ?? "").matchAll(/(\w+)="((?:[^"\\]|\\.)*)"/g)) labels[k] = v;
    samples.push({ name: m[1], labels, value: Number(m[3]) });
  }
  return samples;
}

function snapshot(samples, t) {
  const total = (name) => samples.filter((s) => s.name === name).reduce((a, s) => a + s.value, 0);
  const buckets = samples.filter((s) => s.name === "trajgen_compute_seconds_bucket")
    .map((s) => ({ le: s.labels.le === "+Inf" ? Infinity : Number(s.labels.le), count: s.value }))
    .sort((a, b) => a.le - b.le);
  return { t, requests: total("trajgen_requests_total"), buckets,
           rowsSum: total("trajgen_batch_rows_sum"), rowsCount: total("trajgen_batch_rows_count") };
}

function since(now, before) {
  if (!before) return now;
  return { ...now, requests: now.requests - before.requests,
           rowsSum: now.rowsSum - before.rowsSum, rowsCount: now.rowsCount - before.rowsCount,
           buckets: now.buckets.map((b, i) => ({ le: b.le, count: b.count - (before.buckets[i]?.count ?? 0) })) };
}

/** histogram_quantile: linear inside the bucket holding rank q * total (cumulative counts). */
function quantile(q, buckets) {
  const total = buckets.at(-1)?.count ?? 0;
  if (!total) return null;
  const rank = q * total;
  let lower = 0, below = 0;
  for (const b of buckets) {
    if (b.count >= rank) {
      if (b.le === Infinity) return lower;
      const inside = b.count - below;
      return lower + (b.le - lower) * (inside ? (rank - below) / inside : 0);
    }
    lower = b.le;
    below = b.count;
  }
  return lower;
}

async function pollMetrics() {
  try {
    const now = snapshot(parseMetrics(await api.metrics()), performance.now() / 1e3);
    showMetrics(now);
  } catch (err) {
    $("#m-window").textContent = `metrics unavailable: ${err.title}: ${err.detail}`;
  } finally {
    setTimeout(pollMetrics, METRICS_POLL_MS);
  }
}

function showMetrics(now) {
  const h = metrics.history;
  const last = h.at(-1);
  if (last) {
    metrics.rates = [...metrics.rates, (now.requests - last.requests) / (now.t - last.t)].slice(-SPARK_POINTS);
    $("#m-rate").textContent = metrics.rates.at(-1).toFixed(1);
  }
  h.push(now);
  if (h.length > METRICS_WINDOW) h.shift();
  const recent = since(now, h.length > 1 ? h[0] : null);
  const windowed = h.length > 1 && (recent.buckets.at(-1)?.count ?? 0) > 0;
  const use = windowed ? recent : now;           // idle: fall back to all requests so far
  const ms = (q) => { const v = quantile(q, use.buckets); return v === null ? "–" : (v * 1e3).toFixed(2); };
  $("#m-p50").textContent = ms(0.5);
  $("#m-p99").textContent = ms(0.99);
  $("#m-rows").textContent = use.rowsCount ? (use.rowsSum / use.rowsCount).toFixed(1) : "–";
  $("#m-total").textContent = String(Math.round(now.requests));
  $("#m-window").textContent = windowed ? `latency and rows over the last ${Math.round(now.t - h[0].t)} s`
    : "idle: latency and rows over all requests";
  drawSpark($("#m-spark"), metrics.rates);
}

// -------------------------------------------------------------------------------------- errors

function showError(err) {
  const e = err instanceof ApiError ? err : new ApiError({ title: "Error", detail: String(err) });
  $("#error-title").textContent = e.status ? `${e.status} ${e.title}` : e.title;
  $("#error-detail").textContent = e.detail;
  $("#error-field").textContent = e.field ? `field: ${e.field}` : "";
  $("#error-field").hidden = !e.field;
  $("#error").hidden = false;
  setStatus("bad", "error");
}

function clearError() {
  $("#error").hidden = true;
}

function setStatus(kind, text) {
  const el = $("#status");
  el.className = `pill ${kind}`;
  el.textContent = text;
}

// ------------------------------------------------------------------------------------ start-up

async function connect() {
  setStatus("busy", "connecting…");
  try {
    const [info, openapi] = await Promise.all([api.model(), api.openapi()]);
    applyModel(info, openapi);
    clearError();
    setStatus("ok", "ready");
    requestPlan();
  } catch (err) {
    $("#model").textContent = "not connected";
    showError(err);
  }
  render();
}

function onToken(ev) {
  ev.preventDefault();
  const value = $("#token").value.trim();
  if (value) sessionStorage.setItem(TOKEN_KEY, value); else sessionStorage.removeItem(TOKEN_KEY);
  connect();
}

function wire() {
  for (const el of $$("[data-goal]")) el.addEventListener("input", onGoalInput);
  for (const el of $$("[data-vehicle]")) el.addEventListener("input", onVehicleInput);
  for (const id of ["#refine-steps", "#num-samples", "#jacobians"]) {
    $(id).addEventListener("input", requestPlan);
  }
  $("#vehicle-reset").addEventListener("click", () => {
    state.vehicle = { ...state.vehicleDefaults };
    writeInputs();
    requestPlan();
  });
  $("#jac-state").addEventListener("input", (ev) => {
    const last = Number(ev.target.max);
    state.jacIndex = Number(ev.target.value) >= last ? null : Number(ev.target.value);
    render();
  });
  $("#lattice-draw").addEventListener("click", drawLattice);
  $("#lattice-clear").addEventListener("click", clearLattice);
  $("#sp-on").addEventListener("input", () => { showProfileFields(); requestPlan(); });
  $("#sp-kind").addEventListener("input", () => { showProfileFields(); requestPlan(); });
  for (const el of $$("[data-profile], [data-limit]")) {
    el.addEventListener("input", () => { if ($("#sp-on").checked) requestPlan(); });
  }
  $("#ctl-axis").addEventListener("input", render);
  for (const b of $$("#opt-mode button")) b.addEventListener("click", () => setMode(b.dataset.mode));
  $("#opt-undo").addEventListener("click", undoPlacement);
  $("#opt-clear-line").addEventListener("click", () => clearPlacements("line"));
  $("#opt-clear-obstacles").addEventListener("click", () => clearPlacements("circle"));
  $("#opt-margin").addEventListener("input", render);
  $("#opt-seed").addEventListener("click", seedFan);
  $("#opt-run").addEventListener("click", optimise);
  $("#opt-clear").addEventListener("click", clearOptimization);
  $("#auth").addEventListener("submit", onToken);
  $("#error-close").addEventListener("click", clearError);
  const plan = $("#plan");
  plan.addEventListener("pointerdown", onPointerDown);
  plan.addEventListener("pointermove", onPointerMove);
  plan.addEventListener("pointerup", onPointerUp);
  plan.addEventListener("pointercancel", onPointerUp);
  new ResizeObserver(render).observe(plan);
}

function main() {
  palette = readPalette();
  $("#token").value = token();
  wire();
  setMode("goal");
  showProfileFields();
  writeInputs();
  render();
  connect();
  pollMetrics();
}

main();
