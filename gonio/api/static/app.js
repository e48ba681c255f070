// The gonio dashboard: the runs list, a run's page, the controls and the new-run form.
//
// Views: "#/" (the runs and the new-run form) and "#/runs/ID" (one run). Data comes from the REST
// API; one EventSource on GET /events keeps both views live (progress events update the bars,
// stored events trigger a re-fetch of what they change), and a slow periodic re-fetch covers a
// stream that is down. Every refusal of the API is shown in words in the alert area.

import { api, ApiError, clearToken, describeError, errorOf, getToken, setToken, url } from "./api.js";
import { drawCoverage, historyPlot } from "./plots.js";

/** Seconds between two re-fetches when no event arrived (the fallback of the event stream). */
const FALLBACK_S = 15;
/** Seconds between two coverage re-fetches while a run measures. */
const COVERAGE_S = 3;
/** Events shown on a run's page (the newest). */
const EVENTS_SHOWN = 300;
/** Stored event kinds the stream carries (EventSource has no wildcard listener). */
const STORED_KINDS = ["state", "estimate", "reconstruction", "fault", "calibration", "connected", "link", "message"];

const STATE_MARK = {
  created: "○", running: "▶", paused: "❚❚", completed: "✓", aborted: "■", failed: "✗", interrupted: "!",
};

const app = {
  view: null,          // "home" | "run"
  generation: 0,       // bumped by every view change: answers for an older view are dropped
  root: null,
  runId: null,
  runs: new Map(),     // id -> run (GET /runs)
  devices: new Map(),  // id -> device (GET /devices)
  materials: [],
  plan: null,          // the new-run form's plan summary
  events: new Map(),   // id -> stored event of the shown run
  history: [],         // estimate records of the shown run (GET /runs/{id}/history)
  final: null,
  acting: false,
  abortArmed: null,    // timer while the abort button waits for its confirmation
  lastCoverage: 0,
  timers: {},
  stream: null,
};

// ------------------------------------------------------------------ small helpers

const number = new Intl.NumberFormat(undefined, { maximumFractionDigits: 0 });
const fmt = (n) => (n === null || n === undefined ? "–" : number.format(n));
const pct = (f) => `${(100 * (f || 0)).toFixed(1)} %`;
const ref = (name, root = app.root) => root?.querySelector(`[data-ref="${name}"]`);
const basename = (path) => String(path).split(/[\\/]/).at(-1);

function h(tag, attrs = {}, ...children) {
  const node = document.createElement(tag);
  for (const [key, value] of Object.entries(attrs)) {
    if (value === null || value === undefined || value === false) continue;
    if (key === "class") node.className = value;
    else if (key in node && typeof value !== "string") node[key] = value;
    else node.setAttribute(key, value === true ? "" : String(value));
  }
  for (const child of children.flat()) {
    if (child === null || child === undefined) continue;
    node.append(child instanceof Node ? child : document.createTextNode(String(child)));
  }
  return node;
}

function duration(seconds) {
  if (seconds === null || seconds === undefined || !Number.isFinite(seconds)) return "–";
  const s = Math.round(seconds);
  if (s < 60) return `${s} s`;
  if (s < 3600) return `${Math.floor(s / 60)} min ${String(s % 60).padStart(2, "0")} s`;
  const m = Math.round(s / 60);
  if (m < 24 * 60) return `${Math.floor(m / 60)} h ${String(m % 60).padStart(2, "0")} min`;
  return `${Math.floor(m / 1440)} d ${Math.floor((m % 1440) / 60)} h`;
}

const clock = (t) => (t ? new Date(t * 1000).toLocaleTimeString() : "–");
const db = (v) => (Number.isFinite(v) ? `${v.toFixed(1)} dB` : "–");

/** Run `fn` once, `ms` from the first call; calls meanwhile are folded into it. */
function soon(name, fn, ms = 150) {
  if (app.timers[name]) return;
  app.timers[name] = setTimeout(() => {
    delete app.timers[name];
    fn();
  }, ms);
}

// ------------------------------------------------------------------ messages and the token

function showError(context, error) {
  const box = document.getElementById("alert");
  box.textContent = `${context}: ${describeError(error)}`;
  box.dataset.status = error instanceof ApiError ? String(error.status) : "";
  document.getElementById("alert-dismiss").hidden = false;
}

function clearError() {
  document.getElementById("alert").textContent = "";
  document.getElementById("alert-dismiss").hidden = true;
}

/** The last thing done, with its time (it says what happened then, not the run's state now). */
function notice(text) {
  document.getElementById("notice").textContent = text ? `${new Date().toLocaleTimeString()}: ${text}` : "";
}

function updateTokenState() {
  document.getElementById("token-state").textContent = getToken()
    ? "Token set for this tab."
    : "No token: the controls will be refused.";
}

function initToken() {
  const form = document.getElementById("token-form");
  const input = document.getElementById("token");
  form.addEventListener("submit", (event) => {
    event.preventDefault();
    const token = input.value.trim();
    if (!token) {
      showError("API token", new Error("the field is empty; paste the token gonio serve printed"));
      return;
    }
    setToken(token);
    input.value = "";
    updateTokenState();
    clearError();
    notice("Token kept for this browser tab (it is forgotten when the tab closes).");
  });
  document.getElementById("token-forget").addEventListener("click", () => {
    clearToken();
    updateTokenState();
    notice("Token forgotten.");
  });
  document.getElementById("alert-dismiss").addEventListener("click", clearError);
  updateTokenState();
}

// ------------------------------------------------------------------ shared pieces of the views

function stateBadge(state) {
  return h("span", { class: `state state-${state}` }, `${STATE_MARK[state] ?? "?"} ${state}`);
}

function progressBar(run) {
  const { done, planned, fraction } = run.progress;
  return h("div", { class: "progress-bar" },
    h("progress", { max: Math.max(planned, 1), value: done, "aria-label": `Run ${run.id} progress` }),
    h("span", { class: "pct" }, `${pct(fraction)} (${fmt(done)} of ${fmt(planned)})`));
}

function deviceLabel(run) {
  const device = app.devices.get(run.device_id);
  if (!device) return run.device;
  if (device.kind === "simulator") {
    return `#${device.id} simulator, ${basename(device.simulator?.material ?? "?")} (${device.status})`;
  }
  return `#${device.id} ${device.url}`;
}

/** The predicted render PSNR of the run's table against the truth (no truth used): final table, else latest version. */
function heldOut(run) {
  return run.estimate?.estimated_render_psnr ?? run.estimate?.error_estimate?.estimated_render_psnr;
}

function rateText(run) {
  const rate = run.progress.readings_per_s;
  return Number.isFinite(rate) ? rate.toFixed(rate < 10 ? 1 : 0) : "–";
}

function etaText(run) {
  const { eta_s: eta, done, planned } = run.progress;
  if (done >= planned) return "done";
  if (run.state !== "running") return eta === null || eta === undefined ? "–" : `${duration(eta)} once running`;
  return duration(eta);
}

function newView(name, templateId) {
  app.generation += 1;
  app.view = name;
  const main = document.getElementById("view");
  const content = document.getElementById(templateId).content.firstElementChild.cloneNode(true);
  main.replaceChildren(content);
  app.root = content;
  return app.generation;
}

async function refreshDevices() {
  const devices = await api("GET", "devices");
  app.devices = new Map(devices.map((d) => [d.id, d]));
}

// ------------------------------------------------------------------ the runs list and the new-run form

async function showHome() {
  const generation = newView("home", "tpl-home");
  app.runId = null;
  document.title = "gonio: runs";
  bindNewRun();
  renderRuns();
  await refreshRuns();
  if (generation === app.generation) renderDeviceOptions();
}

async function refreshRuns() {
  try {
    const [runs] = await Promise.all([api("GET", "runs"), refreshDevices()]);
    app.runs = new Map(runs.map((r) => [r.id, r]));
  } catch (error) {
    showError("Loading the runs", error);
    return;
  }
  if (app.view === "home") renderRuns();
}

function renderRuns() {
  const body = ref("runs");
  if (!body) return;
  const runs = [...app.runs.values()].sort((a, b) => b.id - a.id);
  body.replaceChildren(...runs.map((run) => h("tr", { "data-run-id": run.id },
    h("th", { scope: "row" }, h("a", { href: `#/runs/${run.id}` }, `Run ${run.id}`)),
    h("td", {}, deviceLabel(run)),
    h("td", {}, stateBadge(run.state), run.reason ? h("span", { class: "reason-inline" }, ` ${run.reason}`) : null),
    h("td", { class: "progress-cell" }, progressBar(run)),
    h("td", { class: "num" }, rateText(run)),
    h("td", {}, etaText(run)),
    h("td", { class: "num" }, db(heldOut(run))))));
  ref("empty").hidden = runs.length > 0;
}

function renderDeviceOptions() {
  const select = ref("device-select");
  if (!select) return;
  const chosen = select.value;
  const options = [h("option", { value: "new" }, "New simulator")];
  for (const device of [...app.devices.values()].sort((a, b) => a.id - b.id)) {
    const label = device.kind === "simulator"
      ? `#${device.id}: simulator, ${basename(device.simulator?.material ?? "?")} (${device.status})`
      : `#${device.id}: ${device.url}`;
    options.push(h("option", { value: String(device.id) }, device.busy_run ? `${label}, busy with run ${device.busy_run}` : label));
  }
  select.replaceChildren(...options);
  select.value = [...select.options].some((o) => o.value === chosen) ? chosen : "new";
  syncDeviceFields();
}

function fillMaterials() {
  const materials = ref("material-select");
  materials.replaceChildren(...app.materials.map((m) => h("option", { value: m }, m)));
  const reference = ref("reference-select");
  reference.replaceChildren(h("option", { value: "" }, "none (a real sample)"),
    ...app.materials.map((m) => h("option", { value: m }, m)));
}

/** Show the simulator's fields for a new one, and default the reference to the simulated material. */
function syncDeviceFields() {
  const form = ref("plan-form");
  const choice = form.elements.device.value;
  ref("sim-fields").hidden = choice !== "new";
  let material = null;
  if (choice === "new") material = form.elements.material.value;
  else if (app.devices.get(Number(choice))?.kind === "simulator") material = app.devices.get(Number(choice)).simulator.material;
  const reference = form.elements.reference;
  if (material && ![...reference.options].some((o) => o.value === material)) {
    reference.append(h("option", { value: material }, basename(material)));
  }
  reference.value = material ?? "";
}

function bindNewRun() {
  fillMaterials();
  const form = ref("plan-form");
  form.elements.device.addEventListener("change", syncDeviceFields);
  form.elements.material.addEventListener("change", syncDeviceFields);
  syncDeviceFields();
  for (const name of ["rate", "block", "seed"]) {
    form.elements[name].addEventListener("input", () => {  // the plan shown no longer matches the form
      app.plan = null;
      ref("plan-summary").hidden = true;
    });
  }
  form.addEventListener("submit", (event) => {
    event.preventDefault();
    makePlan();
  });
  ref("create").addEventListener("click", () => createRun(false));
  ref("create-start").addEventListener("click", () => createRun(true));
}

function setFormBusy(busy) {
  for (const name of ["plan-button", "create", "create-start"]) {
    const button = ref(name);
    if (button) button.disabled = busy;
  }
}

async function makePlan() {
  const form = ref("plan-form");
  const rate = form.elements.rate.value.trim();
  const seed = form.elements.seed.value.trim();
  const body = {
    rate: rate === "" ? null : Number(rate) / 100,
    block: form.elements.block.value.trim(),
    seed: seed === "" ? 0 : Number(seed),
  };
  setFormBusy(true);
  notice(`Planning ${rate} % of the cells (a few seconds)…`);
  try {
    const plan = await api("POST", "plans", body);
    app.plan = plan;
    clearError();
    ref("plan-title").textContent = `Plan ${plan.id}: ${+(plan.rate * 100).toFixed(3)} %, block ${plan.block.join("x")}, seed ${plan.seed}`;
    ref("plan-cells").textContent = fmt(plan.cells_planned);
    ref("plan-unreachable").textContent = `${fmt(plan.cells_unreachable)} of ${fmt(plan.cells_sampled ?? plan.counts?.sampled)} drawn`;
    ref("plan-duration").textContent = `${plan.estimated} on the rig`;
    ref("plan-full").textContent = plan.full_grid;
    ref("plan-summary").hidden = false;
    notice(`Plan ${plan.id} is ready: ${fmt(plan.cells_planned)} cells, ${plan.estimated}. Create the run to start it.`);
  } catch (error) {
    showError("Planning", error);
    notice("");
  } finally {
    setFormBusy(false);
  }
}

async function createRun(start) {
  const form = ref("plan-form");
  const plan = app.plan;
  if (!plan) {
    showError("Creating the run", new Error("plan it first (the Plan button)"));
    return;
  }
  setFormBusy(true);
  try {
    let deviceId = form.elements.device.value;
    if (deviceId === "new") {
      notice(`Starting a simulator on ${form.elements.material.value}…`);
      const speed = form.elements.speed.value.trim();
      const device = await api("POST", "devices", {
        simulator: { material: form.elements.material.value, noise: form.elements.noise.checked,
                     speed: speed === "" ? 0 : Number(speed) },
      });
      app.devices.set(device.id, device);
      deviceId = device.id;
      renderDeviceOptions();
      form.elements.device.value = String(device.id);
    }
    const body = { plan_id: plan.id, device_id: Number(deviceId) };
    if (form.elements.reference.value) body.reference = form.elements.reference.value;
    let run = await api("POST", "runs", body);
    app.runs.set(run.id, run);
    if (start) run = await api("POST", `runs/${run.id}/start`);
    app.runs.set(run.id, run);
    clearError();
    notice(`Run ${run.id} created${start ? " and started" : ""}.`);
    location.hash = `#/runs/${run.id}`;
  } catch (error) {
    showError("Creating the run", error);
  } finally {
    setFormBusy(false);
  }
}

// ------------------------------------------------------------------ a run's page

async function showRun(id) {
  const generation = newView("run", "tpl-run");
  app.runId = id;
  app.events = new Map();
  app.history = [];
  app.final = null;
  app.lastCoverage = 0;
  document.title = `gonio: run ${id}`;
  for (const button of app.root.querySelectorAll("[data-action]")) {
    button.addEventListener("click", () => act(button.dataset.action, button));
  }
  const base = `runs/${id}`;
  ref("dl-csv").href = url(`${base}/readings.csv`);
  ref("dl-npz").href = url(`${base}/readings.npz`);
  const cached = app.runs.get(id);
  if (cached) renderRun(cached);
  try {
    await refreshDevices();
  } catch {
    // the device label falls back to the run's device field
  }
  if (generation !== app.generation) return;
  await Promise.all([refreshRun(), loadHistory(), loadEvents(), refreshCoverage()]);
}

async function refreshRun() {
  if (app.view !== "run") return;  // a timer set on a run's page that fired after leaving it
  const id = app.runId, generation = app.generation;
  try {
    const run = await api("GET", `runs/${id}`);
    app.runs.set(id, run);
    if (generation === app.generation) renderRun(run);
  } catch (error) {
    if (generation === app.generation) showError(`Loading run ${id}`, error);
  }
}

function renderRun(run) {
  if (app.view !== "run" || run.id !== app.runId) return;
  renderRunHead(run);
  renderPictures(run);
  renderDownloads(run);
}

function renderRunHead(run) {
  ref("id").textContent = String(run.id);
  ref("state").replaceChildren(stateBadge(run.state));
  ref("reason").textContent = run.reason ? `Reason: ${run.reason}` : "";
  const reference = run.reference ? `scored against ${basename(run.reference)}` : "no reference";
  ref("meta").textContent = `Plan ${run.plan_id} on ${deviceLabel(run)}; ${reference}.`;
  const progress = ref("progress");
  const bar = progress.querySelector("progress");
  if (bar) {  // update in place: a screen reader's focus and the bar's animation survive
    bar.max = Math.max(run.progress.planned, 1);
    bar.value = run.progress.done;
    progress.querySelector(".pct").textContent =
      `${pct(run.progress.fraction)} (${fmt(run.progress.done)} of ${fmt(run.progress.planned)})`;
  } else {
    progress.replaceChildren(progressBar(run));
  }
  ref("rate").textContent = rateText(run);
  ref("eta").textContent = etaText(run);
  const estimate = run.estimate;
  ref("estimate").textContent = !estimate ? "none yet"
    : estimate.final ? `final table, ${fmt(estimate.readings)} readings`
    : estimate.version ? `version ${estimate.version}, ${fmt(estimate.readings)} readings` : "none yet";
  ref("heldout").textContent = db(heldOut(run))
    + (run.estimate?.estimated_render_psnr_of ? ` (${run.estimate.estimated_render_psnr_of})` : "");
  const regions = run.estimate?.estimated_render_psnr_regions;
  ref("heldout").title = (run.estimate?.estimated_render_psnr_covers ?? "") + (regions
    ? `. Were only these cells in error: measured ${db(regions.measured)}, in reach ${db(regions.in_reach)}, `
      + `out of reach ${db(regions.out_of_reach)}` : "");
  const metrics = run.metrics;
  ref("metrics-item").hidden = !metrics;
  if (metrics) {
    ref("metrics").textContent = `render PSNR ${db(metrics.render_psnr)}, log RMSE ${metrics.log_rmse?.toFixed(4) ?? "–"}`;
  }
  document.title = `gonio: run ${run.id}, ${run.state} ${pct(run.progress.fraction)}`;
  renderControls(run);
}

function renderControls(run) {
  for (const button of app.root.querySelectorAll("[data-action]")) {
    const allowed = run.allowed.includes(button.dataset.action);
    button.disabled = app.acting || !allowed;
    button.title = allowed ? "" : `not allowed while the run is ${run.state}`;
  }
}

const DOING = { start: "Starting", pause: "Pausing", resume: "Resuming", abort: "Aborting" };

async function act(action, button) {
  const id = app.runId;
  if (action === "abort" && !app.abortArmed) {  // aborting is for good: ask once more, on the button itself
    button.textContent = "Confirm abort";
    app.abortArmed = setTimeout(() => {
      app.abortArmed = null;
      button.textContent = "Abort";
    }, 5000);
    notice("Press “Confirm abort” within 5 s to stop the run for good.");
    return;
  }
  if (action === "abort") {
    clearTimeout(app.abortArmed);
    app.abortArmed = null;
    button.textContent = "Abort";
  }
  app.acting = true;
  const current = app.runs.get(id);
  if (current) renderControls(current);
  notice(`${DOING[action]} run ${id}…`);
  try {
    const run = await api("POST", `runs/${id}/${action}`);
    app.runs.set(id, run);
    clearError();
    notice(`Run ${id}: ${action} done; the run is ${run.state}.`);
    app.acting = false;
    renderRun(run);
  } catch (error) {
    showError(`${action[0].toUpperCase()}${action.slice(1)} run ${id}`, error);
    notice("");
  } finally {
    app.acting = false;
    const run = app.runs.get(id);
    if (run && app.view === "run" && app.runId === id) renderControls(run);
  }
}

async function loadHistory() {
  const id = app.runId, generation = app.generation;
  try {
    const history = await api("GET", `runs/${id}/history`);
    if (generation !== app.generation) return;
    mergeHistory(history.estimates);
    app.final = history.final;
    renderHistory();
  } catch (error) {
    if (generation === app.generation) showError(`Loading the history of run ${id}`, error);
  }
}

function mergeHistory(records) {
  const known = new Set(app.history.map((r) => r.event_id));
  for (const record of records) if (!known.has(record.event_id)) app.history.push(record);
  app.history.sort((a, b) => a.event_id - b.event_id);
}

function renderHistory() {
  if (app.view !== "run") return;
  const run = app.runs.get(app.runId);
  ref("history-plot").replaceChildren(historyPlot(app.history, run?.progress.planned, app.final));
  ref("history-rows").replaceChildren(...app.history.map((r) => h("tr", {},
    h("td", { class: "num" }, r.version ?? "–"), h("td", { class: "num" }, fmt(r.readings)),
    h("td", { class: "num" }, db(r.estimated_render_psnr)),
    h("td", { class: "num" }, db(r.psnr)), h("td", { class: "num" }, r.log_rmse?.toFixed(4) ?? "–"),
    h("td", { class: "num" }, db(r.reference?.render_psnr)), h("td", {}, clock(r.time)))));
  if (app.final) {
    ref("history-rows").append(h("tr", { class: "final-row" },
      h("td", {}, "final"), h("td", { class: "num" }, fmt(app.final.readings)),
      h("td", { class: "num" }, db(app.final.estimated_render_psnr)), h("td", {}, "–"), h("td", {}, "–"),
      h("td", { class: "num" }, db(app.final.metrics?.render_psnr)), h("td", {}, clock(app.final.time))));
  }
}

async function loadEvents() {
  const id = app.runId, generation = app.generation;
  let after = 0;
  try {
    for (;;) {
      const page = await api("GET", `runs/${id}/events?after=${after}&limit=1000`);
      if (generation !== app.generation) return;
      for (const event of page.events) app.events.set(event.id, event);
      if (page.next === null || page.next === undefined) break;
      after = page.next;
    }
  } catch (error) {
    if (generation === app.generation) showError(`Loading the events of run ${id}`, error);
  }
  renderEvents();
}

function describeEvent(event) {
  const d = event.data ?? {};
  switch (event.kind) {
    case "state":
      return `${d.previous ? `${d.previous} → ` : ""}${d.state}${d.reason ? `: ${d.reason}` : ""}`;
    case "estimate":
      return `estimate ${d.version ?? ""} from ${fmt(d.readings)} readings: estimated render PSNR `
        + `${db(d.estimated_render_psnr)}, held-out PSNR ${db(d.psnr)}, `
        + `log RMSE ${d.log_rmse?.toFixed(4) ?? "–"} (${d.seconds?.toFixed(1) ?? "?"} s)`;
    case "reconstruction":
      return `final table from ${fmt(d.readings)} readings in ${d.seconds?.toFixed(1) ?? "?"} s`
        + (d.estimated_render_psnr != null ? `, estimated render PSNR ${db(d.estimated_render_psnr)}` : "")
        + (d.metrics ? `: render PSNR ${db(d.metrics.render_psnr)}` : "");
    case "fault":
      return `${d.error ?? "fault"}: ${d.message ?? ""}${d.while ? ` (${d.while})` : ""}`;
    case "calibration":
      return `white reference at ${d.exposure_ms ?? "?"} ms exposure`;
    case "connected":
      return `connected to ${d.device ?? "the device"}`;
    case "link":
      return `entry ${d.entry}: ${d.retries ?? 0} retried exchange(s), ${d.damaged ?? 0} damaged repl(ies)`
        + (d.reconnects ? `, ${d.reconnects} reconnect(s)` : "");
    default:
      return JSON.stringify(d).slice(0, 200);
  }
}

function renderEvents() {
  const list = ref("events");
  if (!list) return;
  const events = [...app.events.values()].sort((a, b) => b.id - a.id).slice(0, EVENTS_SHOWN);
  list.replaceChildren(...events.map((e) => h("li", { class: `event event-${e.kind}` },
    h("time", { datetime: new Date(e.time * 1000).toISOString() }, clock(e.time)), " ",
    h("strong", {}, e.kind), " ", describeEvent(e))));
  if (!events.length) list.replaceChildren(h("li", { class: "muted" }, "No events yet."));
}

function estimateKey(run) {
  const e = run.estimate;
  if (!e) return null;
  if (e.final) return "final";
  return e.version ? `v${e.version}-${e.readings}` : null;
}

function renderPictures(run) {
  const key = estimateKey(run);
  const comparison = ref("comparison-figure");
  comparison.hidden = !run.reference;
  if (!key) {
    if (!ref("render").dataset.key) {
      ref("render-caption").textContent = "No estimate yet: the first comes after a fifth of the plan's readings.";
    }
    return;
  }
  loadPicture(ref("render"), `runs/${run.id}/render.png`, key, ref("render-caption"), "Reconstruction");
  if (run.reference) {
    loadPicture(ref("comparison"), `runs/${run.id}/comparison.png`, key, ref("comparison-caption"),
                `Reference ${basename(run.reference)}, reconstruction and error map`);
  }
}

/**
 * Show the picture of estimate `key` in `img` once it has loaded (the previous one stays meanwhile);
 * a newer key asked for while loading is loaded next. The API's refusal (409 while the final table
 * is being made) goes in the caption, and the next refresh tries again.
 */
async function loadPicture(img, path, key, caption, what) {
  img.dataset.want = key;
  if (img.dataset.loading) return;
  img.dataset.loading = "1";
  try {
    while (img.isConnected && img.dataset.want !== img.dataset.key) {
      const want = img.dataset.want;
      if (!img.dataset.key) caption.textContent = `${what}: loading (rendering takes a few seconds)…`;
      const response = await fetch(url(`${path}?v=${encodeURIComponent(want)}`), { cache: "no-store" });
      if (!response.ok) {
        const error = await errorOf(response);
        caption.textContent = `${what}: not available yet (${error.status}: ${error.detail})`;
        break;
      }
      const version = response.headers.get("X-Gonio-Estimate-Version");
      const readings = Number(response.headers.get("X-Gonio-Estimate-Readings"));
      const blob = await response.blob();
      const previous = img.src;
      img.src = URL.createObjectURL(blob);
      await img.decode().catch(() => {});
      if (previous.startsWith("blob:")) URL.revokeObjectURL(previous);
      img.dataset.key = want;
      img.dataset.loads = String(Number(img.dataset.loads || 0) + 1);
      caption.textContent = `${what}: ${version === "final" ? "final table" : `estimate ${version}`}, `
        + `${fmt(readings)} readings.`;
    }
  } catch (error) {
    caption.textContent = `${what}: could not be loaded (${error.message}).`;
  } finally {
    delete img.dataset.loading;
  }
}

function renderDownloads(run) {
  const base = `runs/${run.id}`;
  const key = estimateKey(run);
  const table = ref("dl-table");
  const render = ref("dl-render");
  const comparison = ref("dl-comparison");
  for (const [link, path] of [[table, `${base}/table`], [render, `${base}/render.png`], [comparison, `${base}/comparison.png`]]) {
    if (key) {
      link.href = url(path);
      link.removeAttribute("aria-disabled");
    } else {
      link.removeAttribute("href");
      link.setAttribute("aria-disabled", "true");
    }
  }
  if (key) render.download = `run-${run.id}-render.png`;
  if (key) comparison.download = `run-${run.id}-comparison.png`;
  ref("dl-comparison-item").hidden = !run.reference;
  const provenance = ref("dl-provenance");  // the record of the readings, plan and rig exists before any estimate
  provenance.href = url(`${base}/provenance`);
  provenance.download = `run-${run.id}.provenance.json`;
  const suffix = key === "final" ? "" : "-estimate";
  for (const link of ref("dl-formats").querySelectorAll("a")) {
    const format = link.dataset.format || link.dataset.formatRecord;
    const path = link.dataset.format ? `${base}/export?format=${format}` : `${base}/provenance?format=${format}`;
    if (key) {
      link.href = url(path);
      link.removeAttribute("aria-disabled");
      if (link.dataset.formatRecord) link.download = `run-${run.id}${suffix}-${format}.provenance.json`;
    } else {
      link.removeAttribute("href");
      link.setAttribute("aria-disabled", "true");
    }
  }
  ref("dl-table-note").textContent = !key ? "(after the first estimate)"
    : key === "final" ? "(the final table)" : "(the current estimate; the final table once the run completes)";
}

async function refreshCoverage() {
  if (app.view !== "run") return;
  const id = app.runId, generation = app.generation;
  app.lastCoverage = Date.now();
  try {
    const coverage = await api("GET", `runs/${id}/coverage`);
    if (generation !== app.generation) return;
    const canvas = ref("coverage");
    drawCoverage(canvas, coverage);
    let text = `Measured ${fmt(coverage.measured_cells)} of ${fmt(coverage.planned_cells)} planned cells. `;
    if (coverage.reach === "ready") {
      const validCells = coverage.valid.flat().reduce((a, b) => a + b, 0);
      text += `The rig cannot reach ${fmt(coverage.unreachable_cells)} of the ${fmt(validCells)} valid cells `
        + `(${pct(coverage.unreachable_cells / Math.max(validCells, 1))}); the reconstruction fills them in.`;
    } else if (coverage.reach === "pending") {
      text += "The service is working out which cells the rig cannot reach (a few seconds, once per rig)…";
      soon("coverage", refreshCoverage, 2000);
    } else {
      text += `Which cells the rig cannot reach is not known: ${coverage.reach_error}`;
    }
    ref("coverage-summary").textContent = text;
    canvas.setAttribute("aria-label", `Coverage of the theta_h, theta_d plane. ${text}`);
  } catch (error) {
    if (generation === app.generation) showError(`Loading the coverage of run ${id}`, error);
  }
}

// ------------------------------------------------------------------ live updates

function setLive(text) {
  document.getElementById("live").textContent = `Live updates: ${text}`;
}

function onProgress(message) {
  const p = JSON.parse(message.data);
  const run = app.runs.get(p.run_id);
  if (!run) {
    if (app.view === "home") soon("runs", refreshRuns, 300);
    return;
  }
  const stateChanged = run.state !== p.state;
  run.state = p.state;
  Object.assign(run.progress, { done: p.done, planned: p.planned, fraction: p.planned ? p.done / p.planned : 1,
                                readings_per_s: p.readings_per_s, eta_s: p.eta_s });
  if (app.view === "home") soon("render-runs", renderRuns, 50);
  if (app.view === "run" && p.run_id === app.runId) {
    renderRunHead(run);
    if (stateChanged) soon("run", refreshRun);
    if (Date.now() - app.lastCoverage > COVERAGE_S * 1000) refreshCoverage();
  }
}

function onStored(message) {
  const event = JSON.parse(message.data);
  if (app.view === "home") {
    if (["state", "estimate", "reconstruction"].includes(event.kind)) soon("runs", refreshRuns, 300);
    return;
  }
  if (app.view !== "run" || event.run_id !== app.runId || app.events.has(event.id)) return;
  app.events.set(event.id, event);
  soon("events", renderEvents, 100);
  if (event.kind === "estimate") {
    mergeHistory([{ event_id: event.id, ...event.data, time: event.data?.time ?? event.time }]);
    renderHistory();
  } else if (event.kind === "reconstruction") {
    app.final = { event_id: event.id, time: event.time, ...event.data };
    renderHistory();
  }
  if (["state", "estimate", "reconstruction", "fault"].includes(event.kind)) {
    soon("run", refreshRun);
    soon("coverage", refreshCoverage, 300);
  }
}

/**
 * One stream for the whole page; the browser reconnects by itself and resumes by Last-Event-ID.
 * The page reads the present over REST, so the stream starts at the newest event (after=latest)
 * instead of replaying the store's whole history.
 */
function connectEvents() {
  const source = new EventSource(url("events?after=latest"));
  app.stream = source;
  source.addEventListener("open", () => setLive("on"));
  source.addEventListener("error", () => {
    if (source.readyState === EventSource.CLOSED) {
      setLive(`off; retrying, and re-reading every ${FALLBACK_S} s meanwhile`);
      setTimeout(connectEvents, 5000);
    } else {
      setLive(`reconnecting (re-reading every ${FALLBACK_S} s meanwhile)…`);
    }
  });
  source.addEventListener("progress", onProgress);
  for (const kind of STORED_KINDS) source.addEventListener(kind, onStored);
}

function fallbackRefresh() {
  if (document.hidden) return;
  if (app.view === "home") refreshRuns();
  else if (app.view === "run") {
    refreshRun();
    const run = app.runs.get(app.runId);
    if (run?.state === "running") refreshCoverage();
  }
}

// ------------------------------------------------------------------ start

function route() {
  const match = location.hash.match(/^#\/runs\/(\d+)\/?$/);
  if (match) showRun(Number(match[1]));
  else showHome();
}

async function main() {
  initToken();
  try {
    app.materials = (await api("GET", "materials")).materials;
  } catch (error) {
    showError("Loading the materials", error);
  }
  window.addEventListener("hashchange", route);
  route();
  connectEvents();
  setInterval(fallbackRefresh, FALLBACK_S * 1000);
}

main();
