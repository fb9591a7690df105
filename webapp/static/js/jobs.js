// Jobs page: launch a job of every kind the server lists (GET /api/jobs/kinds: the registry of
// training.kinds) with forms built from the training configs' JSON schema, and the cluster resources
// when the server's executor takes them (GET /api/jobs/executor), the queue with live progress and ETA,
// cancel / resume / delete (with undo), and a job's own view at #jobs/ID: curves of any logged metric,
// captioned images, the log, and the results beside the baseline with a red flag when the model is no
// better (streamed over WS /ws/jobs/{id}). Compare overlays one metric of several runs and lists where
// their configs differ.

import { api, attempt, clear, duration, el, fmt, toast, wsUrl } from "./api.js";
import { buildForm } from "./form.js";
import { Plot, color } from "./plot.js";

const ui = {};
let kinds = [];
let form = null;
let executor = null; // {name, resources_schema, defaults}
let resourcesForm = null;
let stream = null;
let detail = null; // {id, metrics: [], log: ""}
let pollTimer = null;
let jobNames = {}; // id -> name, for "waiting for ..." lines
const compare = new Set();
const chosenCurves = new Set(JSON.parse(localStorage.getItem("jobs.curves") || "[]"));
let curvePlot = null;
let comparePlot = null;
const NOT_METRICS = ["step", "epoch", "time", "wall_s", "samples_per_s"];


function badge(state) {
  return el("span", { class: `badge ${state}` }, state);
}

/** "waiting for NAME" while a job is queued behind another, "after NAME" once that one succeeded. */
function dependency(job) {
  if (!job.depends_on) return null;
  const name = jobNames[job.depends_on] || job.depends_on;
  return job.waiting_for
    ? el("span", { class: "dependency waiting", title: job.depends_on }, `waiting for ${name}`)
    : el("span", { class: "dependency", title: job.depends_on }, `after ${name}`);
}

function progressBar(fraction) {
  const bar = el("div");
  bar.style.width = `${(100 * (fraction || 0)).toFixed(1)}%`;
  return el("div", { class: "progress" }, bar);
}

/** Every numeric field the run logged (losses, metrics, lr, ...), in first-seen order. */
function numericKeys(records) {
  const keys = new Set();
  for (const r of records) for (const [k, v] of Object.entries(r)) if (typeof v === "number" && !NOT_METRICS.includes(k)) keys.add(k);
  return [...keys];
}

function renderForm() {
  const kind = kinds.find((k) => k.kind === ui.kind.value);
  const presets = Object.keys(kind.defaults);
  if (!presets.includes(ui.preset.value)) ui.preset.value = presets.includes("tiny") ? "tiny" : presets[0];
  for (const option of ui.preset.options) option.disabled = !presets.includes(option.value);
  ui.representationRow.hidden = !kind.needs_representation;
  // The job's own fields (dataset, representation) are not in the form.
  form = buildForm(kind.schema, kind.defaults[ui.preset.value], ["job", "preset", ...kind.path_fields]);
  clear(ui.form, form.node);
}

// Finished pretraining runs, and queued or running ones: a job launched on those waits until they succeed.
// Refreshed with the queue, so a run that finished reads "succeeded" here too.
async function loadRepresentations(jobs = null) {
  jobs = jobs || (await api("GET", "/api/jobs"));
  const usable = jobs.filter((j) => j.kind === "pretrain" && ["succeeded", "running", "queued"].includes(j.state));
  const chosen = ui.representation.value;
  const signature = JSON.stringify(usable.map((j) => [j.id, j.state, j.name]));
  if (ui.representation.dataset.signature === signature) return;
  ui.representation.dataset.signature = signature;
  clear(ui.representation, el("option", { value: "" }, usable.length ? "choose a pretraining run" : "no pretraining run"),
    usable.map((j) => el("option", { value: j.id }, `${j.name} (${j.state === "succeeded" ? j.id : `${j.state}: starts after it`})`)));
  if (usable.some((j) => j.id === chosen)) ui.representation.value = chosen;
}

async function launch() {
  await attempt(async () => {
    const body = { kind: ui.kind.value, dataset: ui.dataset.value, preset: ui.preset.value, name: ui.name.value.trim(), config: form.read() };
    if (!ui.representationRow.hidden && ui.representation.value) body.representation = ui.representation.value;
    if (resourcesForm) body.resources = resourcesForm.read();
    const job = await api("POST", "/api/jobs", body);
    toast(job.waiting_for ? `Queued ${job.id}: starts when ${job.waiting_for} has succeeded` : `Queued ${job.id}`);
    await loadQueue();
    openJob(job.id);
    ui.detail.scrollIntoView({ block: "start" }); // the new job's own view, not the form above it
  });
}

function jobRow(job) {
  const p = job.progress || {};
  const box = el("input", { type: "checkbox", title: "compare", checked: compare.has(job.id), onchange: (e) => { e.target.checked ? compare.add(job.id) : compare.delete(job.id); drawCompare(); } });
  return el("tr", { dataset: { id: job.id }, class: detail && detail.id === job.id ? "selected" : "" },
    el("td", {}, box),
    el("td", {}, el("a", { href: `#jobs/${job.id}`, onclick: (e) => { e.preventDefault(); openJob(job.id); } }, job.name)),
    el("td", {}, job.kind),
    el("td", { class: "state" }, badge(job.state), " ", dependency(job), job.cluster_state && job.state !== "succeeded" ? el("span", { class: "muted" }, ` ${job.cluster_state}`) : null),
    el("td", {}, progressBar(job.state === "succeeded" ? 1 : p.fraction), el("span", { class: "muted" }, p.eta_s && job.state === "running" ? `ETA ${duration(p.eta_s)}` : "")),
    el("td", {},
      job.cancellable ? el("button", { class: "cancel", onclick: () => act(job.id, "cancel") }, "Cancel") : null,
      job.resumable ? el("button", { class: "resume", onclick: () => act(job.id, "resume") }, "Resume") : null,
      !job.cancellable ? el("button", { class: "delete-job", onclick: () => deleteJob(job) }, "Delete") : null),
    el("td", { class: "muted" }, job.error || ""));
}

async function act(id, action) {
  await attempt(async () => { await api("POST", `/api/jobs/${id}/${action}`); await loadQueue(); });
}

async function deleteJob(job) {
  if (!confirm(`Delete job ${job.name} (${job.id})? Its run directory is kept; Undo or the trash restores it.`)) return;
  await attempt(async () => {
    await api("DELETE", `/api/jobs/${encodeURIComponent(job.id)}`);
    compare.delete(job.id);
    if (detail && detail.id === job.id) closeJob();
    await loadQueue();
    toast(`Deleted job ${job.name}`, { timeoutMs: 10000, action: { label: "Undo", fn: () => attempt(async () => {
      await api("POST", `/api/trash/jobs/${encodeURIComponent(job.id)}/restore`);
      toast(`Job ${job.name} restored`);
      await loadQueue();
    }) } });
  });
}

async function loadQueue() {
  const jobs = await api("GET", "/api/jobs");
  await loadRepresentations(jobs);
  jobNames = Object.fromEntries(jobs.map((j) => [j.id, j.name]));
  clear(ui.queue, jobs.length
    ? el("table", { class: "data", id: "job-table" }, el("thead", {}, el("tr", {}, ["", "name", "kind", "state", "progress", "", ""].map((h) => el("th", {}, h)))), el("tbody", {}, jobs.map(jobRow)))
    : el("p", { class: "muted" }, "No jobs yet."));
}

/** Summary rows: scalars, and the scalars of nested sections as "section.key" (one level). */
function flatten(summary) {
  const rows = [];
  for (const [k, v] of Object.entries(summary)) {
    if (v && typeof v === "object" && !Array.isArray(v)) {
      for (const [k2, v2] of Object.entries(v)) if (typeof v2 !== "object") rows.push([`${k}.${k2}`, v2]);
    } else if (typeof v !== "object") rows.push([k, v]);
  }
  return rows;
}

function renderDetail(job) {
  const p = job.progress || {};
  clear(ui.detailHead, el("h3", {}, job.name, " ", badge(job.state), " ", dependency(job)),
    el("div", { class: "row", style: "align-items:center" }, progressBar(job.state === "succeeded" ? 1 : p.fraction),
      el("span", { class: "mono", id: "job-progress" }, `${fmt(100 * (job.state === "succeeded" ? 1 : p.fraction || 0), 0)} %  step ${p.step ?? 0}/${p.total_steps ?? "?"}  ${p.eta_s && job.state === "running" ? `ETA ${duration(p.eta_s)}` : ""}  ${p.message || ""}`)),
    job.error ? el("p", { class: "badge failed" }, job.error) : null);
  if (job.summary && ui.summary.dataset.job !== job.id) {
    ui.summary.dataset.job = job.id;
    clear(ui.summary, el("div", { id: "job-results" }),
      el("details", {}, el("summary", {}, "Everything in summary.json"), el("table", { class: "data", id: "job-summary" },
        el("tbody", {}, flatten(job.summary).map(([k, v]) => el("tr", {}, el("td", {}, k), el("td", { class: "mono" }, typeof v === "number" && !Number.isInteger(v) ? fmt(v, 4) : String(v))))))));
    attempt(async () => showResults(job, await api("GET", `/api/jobs/${encodeURIComponent(job.id)}/results`)));
  }
  const shown = new Set([...ui.images.querySelectorAll("img")].map((i) => i.dataset.name));
  const latest = {};
  for (const name of job.images) latest[name.replace(/_step\d+\.png$/, "")] = name;
  for (const name of Object.values(latest)) {
    if (shown.has(name)) continue;
    const prefix = name.replace(/_step\d+\.png$/, "");
    for (const old of ui.images.querySelectorAll("figure")) if (old.dataset.prefix === prefix) old.remove();
    ui.images.append(el("figure", { dataset: { prefix } },
      el("img", { src: `/api/jobs/${job.id}/image?name=${encodeURIComponent(name)}`, alt: caption(name), title: name, dataset: { name, prefix } }),
      el("figcaption", {}, caption(name))));
  }
}

/** What a run image shows, from its name (training/pretrain.py writes reconstruction_ and latent_). */
function caption(name) {
  const step = (name.match(/_step(\d+)\.png$/) || [])[1];
  const at = step !== undefined ? ` at step ${Number(step)}` : "";
  if (name.startsWith("reconstruction")) return `Reconstruction${at}: rows in pairs, input frames above the model's reconstruction (the training object, then other objects when given)`;
  if (name.startsWith("latent")) return `Latent${at}: input frames above their latent's first three channels shown as RGB (min-max scaled)`;
  return name;
}

function showResults(job, results) {
  const box = document.getElementById("job-results");
  if (!box) return;
  const hasBaseline = results.metrics.some((m) => m.baseline !== null);
  const flag = results.no_better
    ? el("div", { class: "verdict bad", id: "job-verdict", role: "alert" }, `✘ No better than the ${results.baseline_name || ""} baseline` + (results.verdict ? `: ${results.verdict}` : ": on " + results.metrics.filter((m) => m.no_better).map((m) => m.metric).join(", ")))
    : results.verdict ? el("div", { class: `verdict ${results.no_better === false ? "good" : ""}`, id: "job-verdict" }, results.verdict)
      : results.no_better === false ? el("div", { class: "verdict good", id: "job-verdict" }, `✔ Better than the ${results.baseline_name || ""} baseline on every metric it has`) : null;
  const value = (v, unit) => (v === null || v === undefined ? "–" : unit === "fraction" ? `${fmt(100 * v, 1)} %` : fmt(v, 4));
  clear(box, el("h3", {}, "Results"), flag,
    el("table", { class: "data", id: "results-table" },
      el("thead", {}, el("tr", {}, ["metric", "value", "unit", hasBaseline ? `${results.baseline_name || ""} baseline` : null, hasBaseline ? "vs baseline" : null].filter(Boolean).map((h) => el("th", {}, h)))),
      el("tbody", {}, results.metrics.map((m) => el("tr", { class: m.no_better ? "no-better" : "", dataset: { metric: m.metric } },
        el("td", {}, m.metric), el("td", { class: "mono" }, value(m.value, m.unit)),
        el("td", { class: "muted" }, m.unit === "fraction" ? "%" : m.unit + (m.better ? ` (${m.better} is better)` : "")),
        hasBaseline ? el("td", { class: "mono" }, value(m.baseline, m.unit)) : null,
        hasBaseline ? el("td", {}, m.no_better === null ? "–" : m.no_better ? "✘ no better" : "✔ better") : null)))),
    hasBaseline ? null : el("p", { class: "muted" }, "This run's summary has no baseline to compare with."));
}

function points(records, key) {
  const rows = records.filter((r) => typeof r[key] === "number");
  return { x: rows.map((r) => r.step), y: rows.map((r) => r[key]) };
}

/** The metric picker (every logged metric) and the curves of the chosen ones. */
function drawCurves() {
  const records = detail.metrics;
  const keys = numericKeys(records);
  let chosen = keys.filter((k) => chosenCurves.has(k));
  if (!chosen.length) chosen = keys.filter((k) => /loss|err|acc|mae|l1/i.test(k)).slice(0, 4);
  if (!chosen.length) chosen = keys.slice(0, 1);
  const have = [...ui.curveKeys.querySelectorAll("input")].map((i) => i.value).join();
  if (have !== keys.join()) {
    clear(ui.curveKeys, keys.map((k) => el("label", { class: "curve-key" },
      el("input", { type: "checkbox", value: k, checked: chosen.includes(k), onchange: () => {
        chosenCurves.clear();
        for (const c of ui.curveKeys.querySelectorAll("input:checked")) chosenCurves.add(c.value);
        localStorage.setItem("jobs.curves", JSON.stringify([...chosenCurves]));
        drawCurves();
      } }), k)));
  } else {
    chosen = [...ui.curveKeys.querySelectorAll("input")].filter((i) => i.checked).map((i) => i.value);
  }
  const positive = chosen.every((k) => records.every((r) => typeof r[k] !== "number" || r[k] > 0));
  const logY = ui.logY.value === "log" || (ui.logY.value === "auto" && positive && chosen.some((k) => /loss|l1|err|mae/i.test(k)));
  curvePlot.draw(chosen.map((k) => ({ name: k, ...points(records, k) })),
    { title: "logged metrics", xLabel: "step", xName: "step", yLabel: chosen.length === 1 ? chosen[0] : "value", logY: logY && positive });
}

function flattenConfig(obj, prefix = "", out = {}) {
  for (const [k, v] of Object.entries(obj || {})) {
    if (v && typeof v === "object" && !Array.isArray(v)) flattenConfig(v, `${prefix}${k}.`, out);
    else out[`${prefix}${k}`] = JSON.stringify(v);
  }
  return out;
}

async function drawCompare() {
  if (compare.size < 1) { clear(ui.compare); return; }
  const ids = [...compare];
  const runs = await Promise.all(ids.map(async (id) => ({
    id,
    records: (await api("GET", `/api/jobs/${id}/metrics`)).records,
    config: flattenConfig(await api("GET", `/api/jobs/${id}/config`).catch(() => ({}))),
  })));
  const keys = [...new Set(runs.flatMap((r) => numericKeys(r.records)))];
  if (!ui.compareKey || !keys.includes(ui.compareKey.value)) {
    ui.compareKey = el("select", { onchange: drawCompare, name: "compare-metric" }, keys.map((k) => el("option", { value: k }, k)));
  }
  const key = ui.compareKey.value || keys[0];
  const canvas = el("canvas", { class: "plot", id: "compare-plot" });
  const fields = [...new Set(runs.flatMap((r) => Object.keys(r.config)))].sort();
  const differ = fields.filter((f) => new Set(runs.map((r) => r.config[f] ?? "–")).size > 1);
  clear(ui.compare, el("h3", {}, "Compare runs "), el("label", {}, "metric", ui.compareKey), canvas,
    el("h3", {}, "Config differences"),
    runs.length < 2 ? el("p", { class: "muted" }, "Tick a second run to see how the configs differ.")
      : differ.length ? el("table", { class: "data", id: "config-diff" },
        el("thead", {}, el("tr", {}, el("th", {}, "field"), runs.map((r, i) => el("th", { style: `color:${color(i)}` }, jobNames[r.id] || r.id)))),
        el("tbody", {}, differ.map((f) => el("tr", {}, el("td", { class: "mono" }, f), runs.map((r) => el("td", { class: "mono" }, r.config[f] ?? "–"))))))
        : el("p", { class: "muted", id: "config-diff" }, "The configs are the same."));
  comparePlot = new Plot(canvas, ui.compareTip);
  comparePlot.draw(runs.map((r, i) => ({ name: jobNames[r.id] || r.id, color: color(i), ...points(r.records, key) })), { title: key, xLabel: "step", xName: "step", yLabel: key });
}

function closeJob() {
  if (stream) stream.close();
  stream = null;
  detail = null;
  ui.detail.hidden = true;
  history.replaceState(null, "", "#jobs");
}

function openJob(id) {
  if (stream) stream.close();
  if (location.hash !== `#jobs/${encodeURIComponent(id)}`) history.replaceState(null, "", `#jobs/${encodeURIComponent(id)}`);
  detail = { id, metrics: [], log: "" };
  delete ui.summary.dataset.job;
  ui.log.textContent = "";
  clear(ui.images);
  clear(ui.summary);
  ui.detail.hidden = false;
  for (const tr of ui.queue.querySelectorAll("tr[data-id]")) tr.classList.toggle("selected", tr.dataset.id === id);
  const ws = new WebSocket(wsUrl(`/ws/jobs/${encodeURIComponent(id)}`));
  ws.onmessage = (event) => {
    if (!detail || detail.id !== id) return;
    const m = JSON.parse(event.data);
    renderDetail(m.job);
    if (m.log) {
      const atBottom = ui.log.scrollTop + ui.log.clientHeight >= ui.log.scrollHeight - 4;
      ui.log.append(document.createTextNode(m.log));
      if (atBottom) ui.log.scrollTop = ui.log.scrollHeight;
    }
    if (m.metrics.length) { detail.metrics.push(...m.metrics); drawCurves(); }
  };
  ws.onclose = () => { if (detail && detail.id === id) loadQueue().catch(() => {}); };
  stream = ws;
}

export async function show(page) {
  kinds = await api("GET", "/api/jobs/kinds");
  executor = await api("GET", "/api/jobs/executor");
  const datasets = (await api("GET", "/api/datasets")).map((d) => d.name);
  ui.kind = el("select", { name: "kind", onchange: renderForm }, kinds.map((k) => el("option", { value: k.kind }, `${k.kind}: ${k.title}`)));
  ui.dataset = el("select", { name: "dataset", onchange: () => localStorage.setItem("jobs.dataset", ui.dataset.value) },
    datasets.map((d) => el("option", { value: d }, d)));
  // Start on the dataset last trained on here, else the one the rig records into, else the one being reviewed.
  const recording = await api("GET", "/api/recording").catch(() => null);
  const candidates = [localStorage.getItem("jobs.dataset"), recording && recording.dataset, localStorage.getItem("episodes.dataset")];
  const start = candidates.find((d) => d && datasets.includes(d));
  if (start) ui.dataset.value = start;
  const presets = [...new Set(kinds.flatMap((k) => Object.keys(k.defaults)))];
  ui.preset = el("select", { name: "preset", onchange: renderForm }, presets.map((p) => el("option", { value: p }, p)));
  ui.name = el("input", { name: "name", placeholder: "run name", size: 18 });
  ui.representation = el("select", { name: "representation" });
  ui.representationRow = el("label", {}, "Representation", ui.representation);
  ui.form = el("div", { id: "config-form" });
  resourcesForm = executor.resources_schema ? buildForm(executor.resources_schema, executor.defaults || {}, []) : null;
  ui.queue = el("div", { id: "job-queue" });
  ui.detailHead = el("div");
  ui.curves = el("canvas", { class: "plot wide", id: "job-curves" });
  ui.curveTip = el("div", { class: "plot-tip mono", hidden: true });
  ui.compareTip = el("div", { class: "plot-tip mono", hidden: true });
  ui.curveKeys = el("div", { class: "curve-keys", id: "curve-keys" });
  ui.logY = el("select", { name: "log-y", "aria-label": "y axis", onchange: () => drawCurves() }, ["auto", "linear", "log"].map((v) => el("option", { value: v }, `y: ${v}`)));
  curvePlot = new Plot(ui.curves, ui.curveTip);
  ui.images = el("div", { class: "images", id: "job-images" });
  ui.summary = el("div");
  ui.log = el("pre", { class: "log", id: "job-log" });
  ui.compare = el("div", { class: "panel", id: "compare" });
  ui.detail = el("div", { class: "panel grow", id: "job-detail", hidden: true }, ui.detailHead, ui.summary,
    el("h3", {}, "Curves"), el("div", { class: "toolbar" }, ui.logY, el("span", { class: "muted" }, "drag to zoom, double-click to reset")), ui.curveKeys, ui.curves, ui.curveTip,
    ui.images, el("h3", {}, "Log"), ui.log);
  clear(page,
    el("div", { class: "row" },
      el("div", { class: "panel", style: "max-width: 760px" },
        el("h3", {}, "Launch a training job"),
        el("div", { class: "toolbar" }, el("label", {}, "Kind", ui.kind), el("label", {}, "Dataset", ui.dataset), el("label", {}, "Preset", ui.preset), ui.representationRow, ui.name),
        el("details", {}, el("summary", {}, "Configuration (defaults of the preset)"), ui.form),
        resourcesForm ? el("details", { id: "resources-form" }, el("summary", {}, `Cluster resources (${executor.name})`), resourcesForm.node) : null,
        el("div", { class: "toolbar", style: "margin-top:.6rem" }, el("button", { class: "primary", id: "launch", onclick: launch }, "Launch"))),
      el("div", { class: "panel grow" }, el("h3", {}, "Queue"), ui.queue)),
    el("div", { class: "row", style: "margin-top: .8rem" }, ui.detail),
    el("div", { class: "row", style: "margin-top: .8rem" }, ui.compare, ui.compareTip));
  renderForm();
  await loadQueue();
  pollTimer = setInterval(() => loadQueue().catch(() => {}), 2000);
  const wanted = location.hash.split("/")[1];
  if (wanted) openJob(decodeURIComponent(wanted));
}

export function hide() {
  clearInterval(pollTimer);
  if (stream) stream.close();
  stream = null;
  detail = null;
}

export function onKey() {
  return false;
}

/** #jobs/ID in the address bar (typed, Back, a link): that job's view. */
export function onHash() {
  const wanted = location.hash.split("/")[1];
  if (wanted && (!detail || detail.id !== decodeURIComponent(wanted))) openJob(decodeURIComponent(wanted));
}
