// Episodes page: the datasets (search, delete with undo), every episode of one (thumbnail, duration,
// frames, measured rate, frames lost, pose-valid %, review state) beside a player (play at a speed,
// scrubber, pose plots with hover values, zoom and units; trim, invalid spans and untracked frames
// shaded), the episode's poses in the 3D view, labelling and keyboard review (accept / reject moves on
// to the next unreviewed episode), and exports (MP4 with the pose, CSV, plot PNG). Every change is
// saved to the store at once.

import { api, attempt, clear, datasetPicker, duration, el, fmt, toast } from "./api.js";
import { Plot, savePng } from "./plot.js";
import { viewerFrame } from "./viewer.js";

const ui = {};
let dataset = null;
let episodes = [];
let current = null; // EpisodeInfo of the open episode
let series = null;
let frame = 0;
let spanStart = null;
let frameTimer = null;
let playTimer = null;
let posePlot = null;
let rotPlot = null;

const base = () => `/api/datasets/${encodeURIComponent(dataset)}/episodes`;
const SPEEDS = [0.25, 0.5, 1, 2, 4];
const FILTERS = { all: () => true, unreviewed: (e) => e.review === "unreviewed" && !e.deleted, accepted: (e) => e.review === "accepted" && !e.deleted, rejected: (e) => e.review === "rejected" && !e.deleted, deleted: (e) => e.deleted };

function badge(text, cls = text) {
  return el("span", { class: `badge ${cls}` }, text);
}

function lostText(lost) {
  const parts = Object.entries(lost || {}).filter(([, n]) => n > 0).map(([cause, n]) => `${cause} ${n}`);
  return parts.length ? parts.join(", ") : "0";
}

function row(ep) {
  return el(
    "tr",
    { class: [ep.deleted ? "deleted" : "", current && current.index === ep.index ? "selected" : ""].join(" "), dataset: { index: ep.index, review: ep.review }, onclick: () => open(ep.index) },
    el("td", {}, el("img", { class: "thumb", loading: "lazy", alt: `episode ${ep.index}`, src: ep.n_frames ? `${base()}/${ep.index}/thumbnail` : "" })),
    el("td", {}, String(ep.index)),
    el("td", { class: "object" }, ep.object ?? "–"),
    el("td", {}, duration(ep.duration_s)),
    el("td", { class: "frames" }, `${ep.n_frames ?? 0}${ep.trim ? ` of ${ep.stored_frames}` : ""}`),
    el("td", { class: "rate mono" }, ep.rate_hz ? `${fmt(ep.rate_hz, 1)} Hz` : "–"),
    el("td", { class: "lost mono", title: "frames lost while recording, by cause" }, lostText(ep.frames_lost)),
    el("td", { class: "pose-valid mono" }, ep.pose_valid_fraction === null || ep.pose_valid_fraction === undefined ? "–" : `${fmt(100 * ep.pose_valid_fraction, 0)} %`),
    el("td", { class: "review" }, badge(ep.review), ep.deleted ? badge("deleted", "rejected") : null, ep.recovered ? badge("recovered", "interrupted") : null),
    el("td", { class: "tags" }, ep.tags.map((t) => badge(t, ep.quality_tags.includes(t) ? "quality" : ""))),
  );
}

function shown() {
  return episodes.filter(FILTERS[ui.filter.value] || FILTERS.all);
}

function renderList() {
  const list = shown();
  const counts = Object.fromEntries(Object.keys(FILTERS).map((k) => [k, episodes.filter(FILTERS[k]).length]));
  for (const option of ui.filter.options) option.textContent = `${option.value} (${counts[option.value]})`;
  clear(
    ui.list,
    el("table", { class: "data", id: "episode-table" },
      el("thead", {}, el("tr", {}, ["", "#", "object", "duration", "frames", "rate", "lost", "pose ok", "review", "tags"].map((h) => el("th", {}, h)))),
      el("tbody", {}, list.map(row))),
    episodes.length ? (list.length ? null : el("p", { class: "muted" }, `No ${ui.filter.value} episodes.`)) : el("p", { class: "muted" }, "No episodes yet: record some on the Collect page."),
  );
}

async function loadList() {
  episodes = dataset ? await api("GET", base()) : [];
  renderList();
}

/** Runs of frames whose pose is not tracked, as [start, stop) stored-frame ranges. */
function untrackedRuns(valid) {
  const runs = [];
  let start = null;
  (valid || []).forEach((ok, i) => {
    if (!ok && start === null) start = i;
    if (ok && start !== null) { runs.push([start, i]); start = null; }
  });
  if (start !== null) runs.push([start, valid.length]);
  return runs;
}

function drawPlot() {
  if (!series || !current) return;
  const t0 = series.timestamp[0] || 0;
  const x = series.timestamp.map((t) => t - t0);
  const n = current.stored_frames || x.length;
  const at = (i) => x[Math.max(0, Math.min(n - 1, i))];
  const span = (a, b) => [at(a) - 0.05, at(b - 1) + 0.05]; // half a 10 Hz tick either side: one frame shows
  const measured = Boolean(series.pose);
  const pose = series.pose || series.true_pose;
  const valid = measured ? series.pose_valid : null;
  const shade = [];
  if (current.trim) {
    if (current.trim[0] > 0) shade.push([...span(0, current.trim[0]), "rgba(0,0,0,.10)"]);
    if (current.trim[1] < n) shade.push([...span(current.trim[1], n), "rgba(0,0,0,.10)"]);
  }
  for (const [a, b] of untrackedRuns(valid)) shade.push([...span(a, b), "rgba(239,108,0,.22)"]);
  for (const [a, b] of current.invalid_spans) shade.push([...span(a, Math.min(b, n)), "rgba(198,40,40,.18)"]);
  // A frame whose pose is not tracked is stored as identity: never drawn as data.
  const value = (i, k, scale = 1) => (pose && pose[i] && pose[i][k] !== null && (!valid || valid[i]) ? pose[i][k] * scale : null);
  const source = measured ? "mocap" : series.true_pose ? "simulator truth" : null;
  const common = { cursor: x[frame], shade, xLabel: "time (s)", xName: "t", xUnit: "s" };
  posePlot.draw(pose ? ["x", "y", "z"].map((name, k) => ({ name, x, y: x.map((_, i) => value(i, k, 1000)) })) : [],
    { ...common, title: source ? `object in sensor frame, position (${source})` : "no pose recorded", yLabel: "position (mm)" });
  rotPlot.draw(pose ? ["qx", "qy", "qz", "qw"].map((name, k) => ({ name, x, y: x.map((_, i) => value(i, 3 + k)) })) : [],
    { ...common, title: "rotation (unit quaternion, xyzw)", yLabel: "quaternion" });
  ui.legend.textContent = "shaded: grey trimmed off · orange pose not tracked · red invalid span · drag to zoom, double-click to reset";
}

function showFrame(i) {
  if (!current) return;
  const n = current.stored_frames || 0;
  frame = Math.max(0, Math.min(n - 1, i));
  ui.scrub.value = String(frame);
  const t = series ? series.timestamp[frame] - series.timestamp[0] : null;
  ui.frameNo.textContent = `frame ${frame} / ${n - 1}` + (t !== null && Number.isFinite(t) ? `  ·  ${fmt(t, 2)} s` : "");
  ui.image.src = `${base()}/${current.index}/frames/${frame}`;
  drawPlot();
  clearTimeout(frameTimer);
  frameTimer = setTimeout(() => api("POST", `/api/viewer/episode/frame?frame=${frame}`).catch(() => {}), 120);
}

function play(on = playTimer === null) {
  clearInterval(playTimer);
  playTimer = null;
  ui.play.textContent = on ? "❚❚ Pause" : "▶ Play";
  ui.play.dataset.playing = on ? "1" : "";
  if (!on || !current) return;
  const rate = (current.rate_hz || 10) * Number(ui.speed.value);
  const [start, stop] = current.trim || [0, current.stored_frames];
  if (frame >= stop - 1) showFrame(start);
  playTimer = setInterval(() => {
    if (frame >= stop - 1) { play(false); return; }
    showFrame(frame + 1);
  }, 1000 / rate);
}

function labelForm(ep) {
  const userTags = ep.tags.filter((t) => !ep.quality_tags.includes(t));
  ui.labelObject = el("input", { name: "object", value: ep.object ?? "", size: 16 });
  ui.labelClass = el("input", { name: "class_label", value: ep.class_label ?? "", size: 8 });
  ui.labelTags = el("input", { name: "tags", value: userTags.join(", "), size: 24, placeholder: "comma, separated" });
  ui.labelNotes = el("textarea", { name: "notes" }, ep.notes);
  const spans = el("ul", { id: "invalid-spans" }, ep.invalid_spans.map(([a, b], k) =>
    el("li", {}, `${a}–${b - 1} `, el("button", { onclick: () => removeSpan(k) }, "remove"))));
  return el("div", { class: "panel", id: "labels" },
    el("h3", {}, `Episode ${ep.index}`, " ", badge(ep.review), ep.deleted ? badge("deleted", "rejected") : null),
    el("div", { class: "form-field" }, el("span", {}, "Object"), ui.labelObject),
    el("div", { class: "form-field" }, el("span", {}, "Class"), ui.labelClass),
    el("div", { class: "form-field" }, el("span", {}, "Tags"), el("span", {}, ui.labelTags, " ",
      ep.quality_tags.map((t) => badge(t, "quality")))),
    ep.quality_tags.length ? el("div", { class: "hint muted" }, "Quality tags set by the recorder are kept.") : null,
    el("div", { class: "form-field" }, el("span", {}, "Notes"), ui.labelNotes),
    el("div", { class: "toolbar" },
      el("button", { class: "primary", id: "save-labels", onclick: saveLabels }, "Save labels"),
      el("button", { id: "accept", onclick: () => review("accepted"), title: "a" }, "Accept"),
      el("button", { id: "reject", onclick: () => review("rejected"), title: "n" }, "Reject"),
      ep.review !== "unreviewed" ? el("button", { id: "unreview", onclick: () => review("unreviewed") }, "Mark unreviewed") : null,
      ep.deleted
        ? el("button", { id: "undelete", onclick: () => undelete(), title: "u" }, "Undelete")
        : el("button", { id: "delete", onclick: remove, title: "Del" }, "Delete")),
    el("h3", {}, "Trim"),
    el("div", { class: "toolbar" },
      el("span", { id: "trim-range" }, ep.trim ? `kept ${ep.trim[0]}–${ep.trim[1] - 1}` : "whole episode"),
      el("button", { id: "trim-start", onclick: () => trimAt("start"), title: "[" }, "Start here"),
      el("button", { id: "trim-end", onclick: () => trimAt("end"), title: "]" }, "End here"),
      el("button", { onclick: () => trim(0, ep.stored_frames) }, "Untrim")),
    el("h3", {}, "Invalid spans"),
    el("div", { class: "toolbar" },
      el("button", { id: "span-start", onclick: () => { spanStart = frame; toast(`Invalid span starts at ${frame}`); } }, "Span start"),
      el("button", { id: "span-end", onclick: addSpan }, "Span end")),
    spans,
  );
}

function exports(ep) {
  const url = `${base()}/${ep.index}`;
  return el("div", { class: "toolbar", id: "exports" },
    el("span", { class: "muted" }, "Export:"),
    el("a", { class: "button", href: `${url}/export.mp4`, download: `${dataset}-episode${ep.index}.mp4`, id: "export-mp4" }, "Video (MP4)"),
    el("a", { class: "button", href: `${url}/export.csv`, download: `${dataset}-episode${ep.index}.csv`, id: "export-csv" }, "Poses (CSV)"),
    el("button", { id: "export-png", onclick: () => savePng(ui.plot, `${dataset}-episode${ep.index}-position.png`) }, "Position plot (PNG)"),
    el("button", { onclick: () => savePng(ui.rotPlot, `${dataset}-episode${ep.index}-rotation.png`) }, "Rotation plot (PNG)"));
}

async function open(index) {
  play(false);
  await attempt(async () => {
    current = await api("GET", `${base()}/${index}`);
    series = await api("GET", `${base()}/${index}/series`);
    clear(ui.labels, labelForm(current));
    clear(ui.exports, exports(current));
    ui.scrub.max = String(Math.max(0, (current.stored_frames || 1) - 1));
    ui.player.hidden = false;
    for (const tr of ui.list.querySelectorAll("tr[data-index]")) tr.classList.toggle("selected", Number(tr.dataset.index) === index);
    const selected = ui.list.querySelector("tr.selected");
    if (selected) selected.scrollIntoView({ block: "nearest" });
    showFrame(current.trim ? current.trim[0] : 0);
    if (current.has_pose || series.true_pose) {
      api("POST", "/api/viewer/episode", { dataset, index, source: series.pose ? "pose" : "true_pose" }).catch(() => {});
    }
  });
}

async function refresh(updated) {
  current = updated;
  clear(ui.labels, labelForm(current));
  drawPlot();
  await loadList();
}

async function saveLabels() {
  const tags = ui.labelTags.value.split(",").map((t) => t.trim()).filter(Boolean);
  const cls = ui.labelClass.value.trim();
  const body = { object: ui.labelObject.value.trim() || null, tags, notes: ui.labelNotes.value, class_label: cls === "" ? null : /^-?\d+$/.test(cls) ? Number(cls) : cls };
  await attempt(async () => { await refresh(await api("PATCH", `${base()}/${current.index}`, body)); toast("Labels saved"); });
}

/** The next unreviewed (not deleted) episode after the open one, wrapping around; null when none. */
function nextUnreviewed() {
  const todo = episodes.filter(FILTERS.unreviewed);
  if (!todo.length) return null;
  const after = todo.find((e) => !current || e.index > current.index);
  return (after || todo[0]).index;
}

async function goNextUnreviewed() {
  const next = nextUnreviewed();
  if (next === null) { toast("Every episode is reviewed"); return; }
  await open(next);
}

async function review(state) {
  if (!current) return;
  const ok = await attempt(async () => { await refresh(await api("PATCH", `${base()}/${current.index}`, { review: state })); return true; });
  if (ok && state !== "unreviewed" && ui.advance.checked) {
    const next = nextUnreviewed();
    if (next !== null) await open(next);
  }
}

async function trim(start, stop) {
  await attempt(async () => refresh(await api("POST", `${base()}/${current.index}/trim`, { start, stop })));
}

function trimAt(which) {
  if (!current) return;
  const [start, stop] = current.trim || [0, current.stored_frames];
  if (which === "start") trim(frame, Math.max(stop, frame + 1));
  else trim(Math.min(start, frame), frame + 1);
}

async function addSpan() {
  if (spanStart === null) { toast("Press 'Span start' first", { error: true }); return; }
  const [a, b] = [Math.min(spanStart, frame), Math.max(spanStart, frame) + 1];
  spanStart = null;
  const spans = [...current.invalid_spans, [a, b]];
  await attempt(async () => refresh(await api("PATCH", `${base()}/${current.index}`, { invalid_spans: spans })));
}

async function removeSpan(k) {
  const spans = current.invalid_spans.filter((_, i) => i !== k);
  await attempt(async () => refresh(await api("PATCH", `${base()}/${current.index}`, { invalid_spans: spans })));
}

async function remove() {
  if (!current) return;
  const index = current.index;
  await attempt(async () => {
    await refresh(await api("DELETE", `${base()}/${index}`));
    toast(`Deleted episode ${index}`, { action: { label: "Undo", fn: () => undelete(index) }, timeoutMs: 10000 });
  });
}

async function undelete(index = current && current.index) {
  if (index === null || index === undefined) return;
  await attempt(async () => {
    const updated = await api("POST", `${base()}/${index}/undelete`);
    if (current && current.index === index) await refresh(updated); else await loadList();
  });
}

// --- datasets: search, delete (soft, confirmed, undoable), restore -------------------------------------

let datasetsAsked = 0;

async function loadDatasets() {
  const asked = ++datasetsAsked;
  const [infos, trash] = await Promise.all([api("GET", "/api/datasets"), api("GET", "/api/trash/datasets")]);
  if (asked !== datasetsAsked) return; // a later search is on its way: its answer is the one to show
  const q = ui.search.value.trim().toLowerCase();
  const match = (name) => !q || name.toLowerCase().includes(q);
  clear(ui.datasets,
    el("table", { class: "data", id: "dataset-table" },
      el("thead", {}, el("tr", {}, ["dataset", "episodes", "minutes", "objects", "split", ""].map((h) => el("th", {}, h)))),
      el("tbody", {},
        infos.filter((d) => match(d.name)).map((d) => el("tr", { dataset: { name: d.name }, class: d.name === dataset ? "selected" : "" },
          el("td", {}, el("a", { href: "#episodes", onclick: (e) => { e.preventDefault(); pick(d.name); } }, d.name)),
          el("td", {}, String(d.episodes)), el("td", {}, fmt(d.minutes, 1)),
          el("td", { class: "muted" }, d.objects.map((o) => o.object ?? "–").join(", ")),
          el("td", {}, d.frozen_split ? badge("frozen", "valid") : "–"),
          el("td", {}, el("button", { class: "delete-dataset", onclick: () => deleteDataset(d.name) }, "Delete")))),
        trash.filter(match).map((name) => el("tr", { class: "deleted-dataset" },
          el("td", {}, name), el("td", { colspan: 4, class: "muted" }, "deleted (in the trash)"),
          el("td", {}, el("button", { class: "restore-dataset", onclick: () => restoreDataset(name) }, "Restore")))))),
    infos.length || trash.length ? null : el("p", { class: "muted" }, "No dataset yet."));
}

async function pick(name) {
  dataset = name;
  localStorage.setItem("episodes.dataset", name);
  if (![...ui.picker.options].some((o) => o.value === name)) ui.picker.append(el("option", { value: name }, name));
  ui.picker.value = name;
  current = null;
  ui.player.hidden = true;
  await attempt(async () => { await loadList(); await loadDatasets(); });
}

async function deleteDataset(name) {
  if (!confirm(`Delete dataset ${name}? It is moved to the trash (datasets/.trash/${name}) and can be restored.`)) return;
  await attempt(async () => {
    await api("DELETE", `/api/datasets/${encodeURIComponent(name)}`);
    for (const o of [...ui.picker.options]) if (o.value === name) o.remove();
    if (dataset === name) { dataset = ui.picker.value || null; current = null; ui.player.hidden = true; await loadList(); }
    await loadDatasets();
    toast(`Deleted dataset ${name}`, { timeoutMs: 10000, action: { label: "Undo", fn: () => restoreDataset(name) } });
  });
}

async function restoreDataset(name) {
  await attempt(async () => {
    await api("POST", `/api/trash/datasets/${encodeURIComponent(name)}/restore`);
    toast(`Dataset ${name} restored`);
    await pick(name);
  });
}

export async function show(page) {
  ui.picker = await datasetPicker("episodes.dataset", (name) => pick(name));
  dataset = ui.picker.value || null;
  ui.filter = el("select", { name: "review-filter", "aria-label": "Show", onchange: renderList }, Object.keys(FILTERS).map((k) => el("option", { value: k }, k)));
  ui.filter.value = localStorage.getItem("episodes.filter") || "all";
  ui.filter.addEventListener("change", () => localStorage.setItem("episodes.filter", ui.filter.value));
  ui.advance = el("input", { type: "checkbox", name: "advance", checked: localStorage.getItem("episodes.advance") !== "0",
    onchange: (e) => localStorage.setItem("episodes.advance", e.target.checked ? "1" : "0") });
  ui.search = el("input", { type: "search", name: "dataset-search", placeholder: "search datasets", oninput: () => attempt(loadDatasets) });
  ui.datasets = el("div", { id: "dataset-list" });
  ui.list = el("div", { class: "panel episode-list", id: "episode-list" });
  ui.image = el("img", { class: "frame", alt: "frame", id: "player-frame" });
  ui.scrub = el("input", { type: "range", min: 0, max: 0, value: 0, id: "scrubber", "aria-label": "frame", oninput: (e) => showFrame(Number(e.target.value)) });
  ui.play = el("button", { id: "play", onclick: () => play(), title: "Space" }, "▶ Play");
  ui.speed = el("select", { name: "speed", "aria-label": "speed", onchange: () => { if (playTimer !== null) play(true); } }, SPEEDS.map((s) => el("option", { value: s }, `${s}×`)));
  ui.speed.value = "1";
  ui.frameNo = el("span", { class: "muted mono", id: "frame-no" });
  ui.plot = el("canvas", { class: "plot", id: "pose-plot" });
  ui.rotPlot = el("canvas", { class: "plot", id: "rotation-plot" });
  ui.tip = el("div", { class: "plot-tip mono", id: "plot-tip", hidden: true });
  ui.legend = el("div", { class: "muted small" });
  ui.exports = el("div");
  ui.labels = el("div");
  posePlot = new Plot(ui.plot, ui.tip);
  rotPlot = new Plot(ui.rotPlot, ui.tip);
  ui.player = el("div", { class: "player-column", hidden: true },
    el("div", { class: "panel player" }, ui.image,
      el("div", { class: "toolbar" }, ui.play, el("label", {}, "Speed", ui.speed), ui.frameNo),
      ui.scrub, ui.plot, ui.rotPlot, ui.tip, ui.legend, ui.exports),
    ui.labels,
    el("div", { class: "panel" }, el("h3", {}, "Poses in 3D"), await viewerFrame("episode")));
  clear(page,
    el("div", { class: "toolbar" }, el("label", {}, "Dataset", ui.picker), el("button", { onclick: () => attempt(loadList) }, "Refresh"),
      el("label", {}, "Show", ui.filter), el("label", { title: "After Accept or Reject, open the next unreviewed episode" }, ui.advance, "next unreviewed after a review"),
      el("button", { id: "next-unreviewed", onclick: goNextUnreviewed, title: "g" }, "Next unreviewed")),
    el("details", { class: "panel datasets-panel" }, el("summary", {}, "Datasets"), el("div", { class: "toolbar" }, ui.search), ui.datasets),
    el("div", { class: "episodes-layout" }, ui.list, ui.player));
  page.querySelector(".datasets-panel").addEventListener("toggle", () => attempt(loadDatasets));
  if (dataset) await loadList();
  else ui.list.append(el("p", { class: "muted" }, "No dataset yet."));
}

export function hide() {
  clearTimeout(frameTimer);
  play(false);
}

export function onKey(event) {
  const step = event.shiftKey ? 10 : 1;
  const list = shown();
  const position = current ? list.findIndex((e) => e.index === current.index) : -1;
  switch (event.key) {
    case "ArrowRight": showFrame(frame + step); break;
    case "ArrowLeft": showFrame(frame - step); break;
    case " ": play(); break;
    case "j": if (list.length) open(list[Math.min(list.length - 1, position + 1)].index); break;
    case "k": if (list.length) open(list[Math.max(0, position - 1)].index); break;
    case "g": goNextUnreviewed(); break;
    case "[": trimAt("start"); break;
    case "]": trimAt("end"); break;
    case "a": review("accepted"); break;
    case "n": review("rejected"); break;
    case "Delete": remove(); break;
    case "u": undelete(); break;
    default: return false;
  }
  return true;
}
