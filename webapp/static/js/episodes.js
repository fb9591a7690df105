// Episodes page: every episode of a dataset (thumbnail, duration, object, status), a player with a
// scrubber, pose plots and the episode's poses in the 3D view, and labelling (object/class, tags, notes,
// trim, invalid spans, accept/reject, delete with undo). Every change is saved to the store at once.

import { api, attempt, clear, datasetPicker, duration, el, toast } from "./api.js";
import { plot } from "./plot.js";
import { viewerFrame } from "./viewer.js";

const ui = {};
let dataset = null;
let episodes = [];
let current = null; // EpisodeInfo of the open episode
let series = null;
let frame = 0;
let spanStart = null;
let frameTimer = null;

const base = () => `/api/datasets/${encodeURIComponent(dataset)}/episodes`;

function badge(text, cls = text) {
  return el("span", { class: `badge ${cls}` }, text);
}

function row(ep) {
  const tr = el(
    "tr",
    { class: [ep.deleted ? "deleted" : "", current && current.index === ep.index ? "selected" : ""].join(" "), dataset: { index: ep.index }, onclick: () => open(ep.index) },
    el("td", {}, el("img", { class: "thumb", loading: "lazy", alt: `episode ${ep.index}`, src: ep.n_frames ? `${base()}/${ep.index}/thumbnail` : "" })),
    el("td", {}, String(ep.index)),
    el("td", { class: "object" }, ep.object ?? "–"),
    el("td", {}, duration(ep.duration_s)),
    el("td", {}, `${ep.n_frames ?? 0}${ep.trim ? ` of ${ep.stored_frames}` : ""}`),
    el("td", {}, badge(ep.status), ep.deleted ? badge("deleted", "rejected") : null, ep.recovered ? badge("recovered", "interrupted") : null),
    el("td", { class: "tags" }, ep.tags.map((t) => badge(t, ""))),
  );
  return tr;
}

async function loadList() {
  episodes = await api("GET", base());
  clear(
    ui.list,
    el("table", { class: "data", id: "episode-table" },
      el("thead", {}, el("tr", {}, ["", "#", "object", "duration", "frames", "status", "tags"].map((h) => el("th", {}, h)))),
      el("tbody", {}, episodes.map(row))),
    episodes.length ? null : el("p", { class: "muted" }, "No episodes yet: record some on the Collect page."),
  );
}

function drawPlot() {
  if (!series || !current) return;
  const t0 = series.timestamp[0] || 0;
  const x = series.timestamp.map((t) => t - t0);
  const pose = series.pose || series.true_pose;
  const shade = [];
  const n = current.stored_frames || x.length;
  if (current.trim) {
    if (current.trim[0] > 0) shade.push([x[0], x[current.trim[0]] ?? x[0], "rgba(0,0,0,.08)"]);
    if (current.trim[1] < n) shade.push([x[current.trim[1] - 1] ?? x[n - 1], x[n - 1], "rgba(0,0,0,.08)"]);
  }
  for (const [a, b] of current.invalid_spans) shade.push([x[a] ?? 0, x[Math.min(b, n) - 1] ?? x[n - 1], "rgba(198,40,40,.15)"]);
  const lines = pose
    ? ["x", "y", "z"].map((name, k) => ({ name: `${name} (mm)`, x, y: pose.map((p) => (p && p[k] !== null ? p[k] * 1000 : null)) }))
    : [];
  plot(ui.plot, lines, { cursor: x[frame], shade, title: series.pose ? "object in sensor frame (mocap)" : series.true_pose ? "object in sensor frame (simulator truth)" : "no pose recorded" });
  const quats = pose ? ["qx", "qy", "qz", "qw"].map((name, k) => ({ name, x, y: pose.map((p) => (p && p[3 + k] !== null ? p[3 + k] : null)) })) : [];
  plot(ui.rotPlot, quats, { cursor: x[frame], shade, title: "rotation (quaternion, xyzw)" });
}

function showFrame(i) {
  if (!current) return;
  const n = current.stored_frames || 0;
  frame = Math.max(0, Math.min(n - 1, i));
  ui.scrub.value = String(frame);
  ui.frameNo.textContent = `frame ${frame} / ${n - 1}`;
  ui.image.src = `${base()}/${current.index}/frames/${frame}`;
  drawPlot();
  clearTimeout(frameTimer);
  frameTimer = setTimeout(() => api("POST", `/api/viewer/episode/frame?frame=${frame}`).catch(() => {}), 120);
}

function labelForm(ep) {
  ui.labelObject = el("input", { name: "object", value: ep.object ?? "", size: 16 });
  ui.labelClass = el("input", { name: "class_label", value: ep.class_label ?? "", size: 8 });
  ui.labelTags = el("input", { name: "tags", value: ep.tags.join(", "), size: 24, placeholder: "comma, separated" });
  ui.labelNotes = el("textarea", { name: "notes" }, ep.notes);
  const spans = el("ul", { id: "invalid-spans" }, ep.invalid_spans.map(([a, b], k) =>
    el("li", {}, `${a}–${b - 1} `, el("button", { onclick: () => removeSpan(k) }, "remove"))));
  return el("div", { class: "panel", id: "labels" },
    el("h3", {}, `Episode ${ep.index}`, " ", badge(ep.status), ep.deleted ? badge("deleted", "rejected") : null),
    el("div", { class: "form-field" }, el("span", {}, "Object"), ui.labelObject),
    el("div", { class: "form-field" }, el("span", {}, "Class"), ui.labelClass),
    el("div", { class: "form-field" }, el("span", {}, "Tags"), ui.labelTags),
    el("div", { class: "form-field" }, el("span", {}, "Notes"), ui.labelNotes),
    el("div", { class: "toolbar" },
      el("button", { class: "primary", id: "save-labels", onclick: saveLabels }, "Save labels"),
      el("button", { id: "accept", onclick: () => setStatus("valid"), title: "a" }, "Accept"),
      el("button", { id: "reject", onclick: () => setStatus("rejected"), title: "n" }, "Reject"),
      ep.deleted
        ? el("button", { id: "undelete", onclick: undelete, title: "u" }, "Undelete")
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

async function open(index) {
  await attempt(async () => {
    current = await api("GET", `${base()}/${index}`);
    series = await api("GET", `${base()}/${index}/series`);
    clear(ui.labels, labelForm(current));
    ui.scrub.max = String(Math.max(0, (current.stored_frames || 1) - 1));
    ui.player.hidden = false;
    for (const tr of ui.list.querySelectorAll("tr[data-index]")) tr.classList.toggle("selected", Number(tr.dataset.index) === index);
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

async function setStatus(status) {
  if (!current) return;
  await attempt(async () => refresh(await api("PATCH", `${base()}/${current.index}`, { status })));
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

export async function show(page) {
  ui.picker = await datasetPicker("episodes.dataset", (name) => { dataset = name; current = null; ui.player.hidden = true; loadList(); });
  dataset = ui.picker.value || null;
  ui.list = el("div", { class: "panel grow", id: "episode-list" });
  ui.image = el("img", { class: "frame", alt: "frame", id: "player-frame" });
  ui.scrub = el("input", { type: "range", min: 0, max: 0, value: 0, id: "scrubber", "aria-label": "frame", oninput: (e) => showFrame(Number(e.target.value)) });
  ui.frameNo = el("div", { class: "muted mono", id: "frame-no" });
  ui.plot = el("canvas", { class: "plot", id: "pose-plot" });
  ui.rotPlot = el("canvas", { class: "plot", id: "rotation-plot" });
  ui.labels = el("div");
  ui.player = el("div", { class: "row player", hidden: true },
    el("div", { class: "panel" }, ui.image, ui.scrub, ui.frameNo, ui.plot, ui.rotPlot),
    el("div", { class: "panel" }, el("h3", {}, "Poses in 3D"), await viewerFrame("episode")),
    ui.labels);
  clear(page,
    el("div", { class: "toolbar" }, el("label", {}, "Dataset", ui.picker), el("button", { onclick: loadList }, "Refresh")),
    ui.player,
    el("div", { class: "row", style: "margin-top: .8rem" }, ui.list));
  if (dataset) await loadList();
  else ui.list.append(el("p", { class: "muted" }, "No dataset yet."));
}

export function hide() {
  clearTimeout(frameTimer);
}

export function onKey(event) {
  const step = event.shiftKey ? 10 : 1;
  const position = current ? episodes.findIndex((e) => e.index === current.index) : -1;
  switch (event.key) {
    case "ArrowRight": showFrame(frame + step); break;
    case "ArrowLeft": showFrame(frame - step); break;
    case "j": if (episodes.length) open(episodes[Math.min(episodes.length - 1, position + 1)].index); break;
    case "k": if (episodes.length) open(episodes[Math.max(0, position - 1)].index); break;
    case "[": trimAt("start"); break;
    case "]": trimAt("end"); break;
    case "a": setStatus("valid"); break;
    case "n": setStatus("rejected"); break;
    case "Delete": remove(); break;
    case "u": undelete(); break;
    default: return false;
  }
  return true;
}
