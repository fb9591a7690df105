// Collect page: live tactile image, pose numbers, 3D view, health line, minutes against the target,
// dataset/object pickers, Record (countdown) / Stop / Discard last. The recording belongs to the
// server: this page only shows and changes the shared state, so a reload shows the same recording.

import { api, attempt, clear, datasetPicker, el, fmt, toast } from "./api.js";
import { LiveView } from "./live.js";
import { viewerFrame } from "./viewer.js";

let view = null;
let state = null;
let toasted = undefined; // uuid of the last episode whose end was toasted (undefined: nothing seen yet)
const ui = {};

function poseRows(header) {
  const pose = header.pose || header.true_pose;
  const source = header.pose ? (header.pose_valid ? "mocap" : "mocap (not tracked)") : header.true_pose ? "simulator truth" : "no pose";
  const cells = pose
    ? [
        ["x / y / z (mm)", `${fmt(pose[0] * 1000, 1)}  ${fmt(pose[1] * 1000, 1)}  ${fmt(pose[2] * 1000, 1)}`],
        ["qx qy qz qw", pose.slice(3).map((v) => fmt(v, 3)).join("  ")],
      ]
    : [];
  return [el("tr", {}, el("td", {}, "source"), el("td", {}, source)), ...cells.map(([k, v]) => el("tr", {}, el("td", {}, k), el("td", {}, v)))];
}

function showStatus(status) {
  state = status;
  const health = status.health;
  const busy = health && health.state !== "idle";
  ui.record.disabled = !health || busy || Boolean(status.problem);
  ui.stop.disabled = !busy;
  // Only the episode recorded here last, while it is still the dataset's last one (the server decides).
  ui.discard.disabled = !health || busy || status.discardable === null || status.discardable === undefined;
  ui.problem.hidden = !status.problem;
  ui.problem.textContent = status.problem ? `${status.problem}: choose another dataset, or make a new one` : "";
  ui.dataset.disabled = busy;
  ui.object.disabled = busy;
  ui.line.textContent = status.line || "";
  document.getElementById("health").textContent = status.line || "";
  if (health) {
    const fraction = Math.min(1, health.minutes_recorded / health.target_minutes);
    ui.bar.style.width = `${(100 * fraction).toFixed(1)}%`;
    ui.minutes.textContent = `${fmt(health.minutes_recorded, 1)} / ${health.target_minutes} min of ${status.object || "?"}`;
    ui.countdown.hidden = health.state !== "countdown";
    ui.countdown.textContent = Math.ceil(health.countdown_left_s);
    ui.recDot.hidden = health.state !== "recording";
    ui.recDot.textContent = `REC ${health.episode_frames} frames ${fmt(health.episode_s, 1)} s`;
    ui.page.dataset.state = health.state;
  }
  if (status.dataset && ui.dataset.value !== status.dataset && !busy) {
    if (![...ui.dataset.options].some((o) => o.value === status.dataset)) ui.dataset.append(el("option", { value: status.dataset }, status.dataset));
    ui.dataset.value = status.dataset;
  }
  if (status.object && document.activeElement !== ui.object) ui.object.value = status.object;
  savedToast(status.last_result, busy);
}

/** "Saved episode N" once per episode, however it ended (Stop, its duration, the sensor going away).
 * The first status the page sees only sets the baseline: a reload does not toast an old episode. */
function savedToast(result, busy) {
  const uuid = result ? result.uuid : null;
  if (toasted === undefined) { toasted = uuid; return; }
  if (busy || !result || result.index === null || uuid === toasted) return;
  toasted = uuid;
  toast(`Saved episode ${result.index}: ${result.frames} frames, ${fmt(result.duration_s, 1)} s`);
}

async function select() {
  const dataset = ui.dataset.value;
  const object = ui.object.value.trim();
  if (!dataset || !object) return;
  showStatus(await api("POST", "/api/recording/select", { dataset, object }));
}

export async function record() {
  if (!ui.record || ui.record.disabled) return;
  await attempt(async () => {
    const body = { dataset: ui.dataset.value, object: ui.object.value.trim(), countdown_s: Number(ui.countdownS.value) };
    if (ui.durationS.value) body.duration_s = Number(ui.durationS.value);
    showStatus(await api("POST", "/api/recording/start", body));
  });
}

export async function stop() {
  if (!ui.stop || ui.stop.disabled) return;
  await attempt(async () => {
    showStatus(await api("POST", "/api/recording/stop"));
  });
}

/** Soft-deletes the episode recorded here last; the toast's Undo restores it (so no confirm first). */
export async function discardLast() {
  if (!ui.discard || ui.discard.disabled) return;
  await attempt(async () => {
    const status = await api("POST", "/api/recording/discard-last");
    showStatus(status);
    const ep = status.discarded;
    const dataset = status.dataset;
    toast(`Discarded episode ${ep.index} (shown as deleted in Episodes)`, {
      timeoutMs: 10000,
      action: { label: "Undo", fn: () => attempt(async () => {
        await api("POST", `/api/datasets/${encodeURIComponent(dataset)}/episodes/${ep.index}/undelete`);
        toast(`Episode ${ep.index} restored`);
        showStatus(await api("GET", "/api/recording"));
      }) },
    });
  });
}

async function newDataset() {
  const name = prompt("Name of the new dataset (letters, digits, _ . -)");
  if (!name) return;
  await attempt(async () => {
    await api("POST", "/api/datasets", { name });
    ui.dataset.append(el("option", { value: name }, name));
    ui.dataset.value = name;
    await select();
  });
}

export async function show(page) {
  ui.page = page;
  ui.dataset = await datasetPicker("collect.dataset", () => attempt(select));
  ui.object = el("input", { name: "object", list: "objects", placeholder: "object", size: 14, onchange: () => attempt(select) });
  ui.countdownS = el("input", { type: "number", name: "countdown", min: 0, max: 30, step: 1, value: 3 });
  ui.durationS = el("input", { type: "number", name: "duration", min: 1, max: 3600, step: 1, placeholder: "until Stop" });
  ui.record = el("button", { class: "record", id: "record", onclick: record, title: "r" }, "● Record");
  ui.stop = el("button", { id: "stop", onclick: stop, title: "s / Esc" }, "■ Stop");
  ui.discard = el("button", { id: "discard", onclick: discardLast, title: "x" }, "Discard last");
  ui.canvas = el("canvas", { width: 320, height: 240, id: "live-canvas" });
  ui.countdown = el("div", { class: "countdown", hidden: true });
  ui.recDot = el("div", { class: "rec-dot", hidden: true });
  ui.pose = el("table", { class: "pose", id: "pose" });
  ui.line = el("div", { class: "mono", id: "health-line" });
  ui.problem = el("div", { class: "warning", id: "dataset-problem", role: "alert", hidden: true });
  ui.bar = el("div");
  ui.minutes = el("span", { class: "muted" });
  const objects = el("datalist", { id: "objects" }, ["ball", "allen_key", "usb_plug", "nut", "screw", "strawberry"].map((o) => el("option", { value: o })));
  clear(
    page,
    el("div", { class: "toolbar" },
      el("label", {}, "Dataset", ui.dataset), el("button", { onclick: newDataset }, "New…"),
      el("label", {}, "Object", ui.object), objects,
      el("label", {}, "Countdown (s)", ui.countdownS), el("label", {}, "Duration (s)", ui.durationS),
      ui.record, ui.stop, ui.discard),
    el("div", { class: "panel", style: "margin-bottom: .8rem" }, ui.problem, ui.line,
      el("div", { class: "row", style: "align-items: center; margin-top: .4rem" }, el("div", { class: "progress grow", id: "minutes-bar" }, ui.bar), ui.minutes)),
    el("div", { class: "row" },
      el("div", { class: "panel" }, el("h3", {}, "Live tactile image"), el("div", { class: "live-image" }, ui.canvas, ui.countdown, ui.recDot), ui.pose),
      el("div", { class: "panel" }, el("h3", {}, "3D view"), await viewerFrame("live"))),
  );
  toasted = undefined;
  view = new LiveView(ui.canvas, { onFrame: (h) => clear(ui.pose, poseRows(h)), onStatus: showStatus });
  showStatus(await api("GET", "/api/recording"));
}

export function hide() {
  if (view) view.close();
  view = null;
}

export function onKey(event) {
  if (event.key === "r") record();
  else if (event.key === "s" || event.key === "Escape") stop();
  else if (event.key === "x") discardLast();
  else return false;
  return true;
}

export function currentState() {
  return state;
}
