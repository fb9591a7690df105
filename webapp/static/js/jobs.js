// Jobs page: launch a job of every kind the server lists (GET /api/jobs/kinds: the registry of
// training.kinds) with forms built from the training configs' JSON schema, and the cluster resources
// when the server's executor takes them (GET /api/jobs/executor), the queue with live progress and ETA,
// a job's loss curves, images, log and final metrics (streamed over WS /ws/jobs/{id}), cancel / resume,
// and a comparison of runs.

import { api, attempt, clear, duration, el, fmt, toast, wsUrl } from "./api.js";
import { buildForm } from "./form.js";
import { color, plot } from "./plot.js";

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

function numericKeys(records) {
  const keys = new Set();
  for (const r of records) for (const [k, v] of Object.entries(r)) if (typeof v === "number" && !["step", "epoch", "time", "samples_per_s", "lr"].includes(k)) keys.add(k);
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
async function loadRepresentations() {
  const jobs = await api("GET", "/api/jobs");
  const usable = jobs.filter((j) => j.kind === "pretrain" && ["succeeded", "running", "queued"].includes(j.state));
  const chosen = ui.representation.value;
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
    await loadRepresentations();
    openJob(job.id);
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
      job.resumable ? el("button", { class: "resume", onclick: () => act(job.id, "resume") }, "Resume") : null),
    el("td", { class: "muted" }, job.error || ""));
}

async function act(id, action) {
  await attempt(async () => { await api("POST", `/api/jobs/${id}/${action}`); await loadQueue(); });
}

async function loadQueue() {
  const jobs = await api("GET", "/api/jobs");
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
  if (job.summary) {
    clear(ui.summary, el("h3", {}, "Final metrics"), el("table", { class: "data", id: "job-summary" },
      el("tbody", {}, flatten(job.summary).map(([k, v]) => el("tr", {}, el("td", {}, k), el("td", { class: "mono" }, typeof v === "number" && !Number.isInteger(v) ? fmt(v, 4) : String(v)))))));
  }
  const shown = new Set([...ui.images.querySelectorAll("img")].map((i) => i.dataset.name));
  const latest = {};
  for (const name of job.images) latest[name.replace(/_step\d+\.png$/, "")] = name;
  for (const name of Object.values(latest)) {
    if (shown.has(name)) continue;
    const prefix = name.replace(/_step\d+\.png$/, "");
    for (const old of ui.images.querySelectorAll("img")) if (old.dataset.prefix === prefix) old.remove();
    ui.images.append(el("img", { src: `/api/jobs/${job.id}/image?name=${encodeURIComponent(name)}`, alt: name, title: name, dataset: { name, prefix } }));
  }
}

function drawCurves() {
  const records = detail.metrics;
  const keys = numericKeys(records).filter((k) => /loss|err|acc|mae/i.test(k)).slice(0, 6);
  plot(ui.curves, keys.map((k) => ({ name: k, x: records.filter((r) => k in r).map((r) => r.step), y: records.filter((r) => k in r).map((r) => r[k]) })), { title: "metrics over steps", logY: keys.every((k) => records.every((r) => !(k in r) || r[k] > 0)) });
}

async function drawCompare() {
  if (compare.size < 1) { clear(ui.compare); return; }
  const runs = await Promise.all([...compare].map(async (id) => ({ id, records: (await api("GET", `/api/jobs/${id}/metrics`)).records })));
  const keys = [...new Set(runs.flatMap((r) => numericKeys(r.records)))];
  if (!ui.compareKey || !keys.includes(ui.compareKey.value)) {
    ui.compareKey = el("select", { onchange: drawCompare }, keys.map((k) => el("option", { value: k }, k)));
  }
  const key = ui.compareKey.value || keys[0];
  const canvas = el("canvas", { class: "plot", id: "compare-plot" });
  clear(ui.compare, el("h3", {}, "Compare runs "), el("label", {}, "metric", ui.compareKey), canvas);
  plot(canvas, runs.map((r, i) => ({ name: jobNames[r.id] || r.id, color: color(i), x: r.records.filter((m) => key in m).map((m) => m.step), y: r.records.filter((m) => key in m).map((m) => m[key]) })), { title: key });
}

function openJob(id) {
  if (stream) stream.close();
  detail = { id, metrics: [], log: "" };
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
  ui.curves = el("canvas", { class: "plot", id: "job-curves" });
  ui.images = el("div", { class: "images", id: "job-images" });
  ui.summary = el("div");
  ui.log = el("pre", { class: "log", id: "job-log" });
  ui.compare = el("div", { class: "panel", id: "compare" });
  ui.detail = el("div", { class: "panel", id: "job-detail", hidden: true }, ui.detailHead, ui.curves, ui.summary, ui.images, el("h3", {}, "Log"), ui.log);
  clear(page,
    el("div", { class: "row" },
      el("div", { class: "panel", style: "max-width: 760px" },
        el("h3", {}, "Launch a training job"),
        el("div", { class: "toolbar" }, el("label", {}, "Kind", ui.kind), el("label", {}, "Dataset", ui.dataset), el("label", {}, "Preset", ui.preset), ui.representationRow, ui.name),
        el("details", {}, el("summary", {}, "Configuration (defaults of the preset)"), ui.form),
        resourcesForm ? el("details", { id: "resources-form" }, el("summary", {}, `Cluster resources (${executor.name})`), resourcesForm.node) : null,
        el("div", { class: "toolbar", style: "margin-top:.6rem" }, el("button", { class: "primary", id: "launch", onclick: launch }, "Launch"))),
      el("div", { class: "panel grow" }, el("h3", {}, "Queue"), ui.queue)),
    el("div", { class: "row", style: "margin-top: .8rem" }, ui.detail, ui.compare));
  renderForm();
  await loadRepresentations();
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
