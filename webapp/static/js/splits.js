// Splits page: make (preview), view and freeze an episode-level split, see each episode's side, and
// run the leakage audit on the frozen split.

import { ApiError, api, attempt, clear, datasetPicker, el, fmt, toast } from "./api.js";

const ui = {};
let dataset = null;

const base = () => `/api/datasets/${encodeURIComponent(dataset)}`;

/** A number field's value; an empty or malformed field is an error naming it (never a silent 0). */
function number(input, label, { integer = false } = {}) {
  const text = input.value.trim();
  const value = Number(text);
  if (text === "" || !Number.isFinite(value) || (integer && !Number.isInteger(value))) {
    input.classList.add("invalid");
    input.focus();
    throw new Error(`${label}: give ${integer ? "a whole number" : "a number"} (it is empty or not a number)`);
  }
  input.classList.remove("invalid");
  return value;
}

function config() {
  const body = {
    mode: ui.mode.value,
    val_ratio: number(ui.val, "Val ratio"),
    test_ratio: number(ui.test, "Test ratio"),
    seed: number(ui.seed, "Seed", { integer: true }),
    group_by: ui.group.value || null,
  };
  if (ui.maxTrain.value.trim()) body.max_train_episodes = number(ui.maxTrain, "Max train episodes", { integer: true });
  return body;
}

async function showSplit(view, heading) {
  const episodes = await api("GET", `${base()}/episodes`);
  const sideOf = {};
  for (const [side, indices] of Object.entries(view.indices)) for (const i of indices) sideOf[i] = side;
  const excluded = Object.fromEntries(view.split.excluded.map((e) => [e.index, e.reason]));
  const s = view.split;
  clear(ui.result,
    el("h3", {}, heading, " ", view.frozen ? el("span", { class: "badge valid", id: "frozen-badge" }, "frozen") : el("span", { class: "badge" }, "preview")),
    el("p", { class: "mono" }, `mode ${s.mode}, seed ${s.seed}, val ${s.val_ratio}, test ${s.test_ratio}, group by ${s.group_by ?? "episode"}; ` +
      `${s.excluded.length} excluded` + (s.digest ? `; digest ${s.digest.slice(0, 12)}` : "")),
    el("table", { class: "data", id: "split-sides" },
      el("thead", {}, el("tr", {}, ["side", "episodes", "minutes"].map((h) => el("th", {}, h)))),
      el("tbody", {}, ["train", "val", "test"].map((side) => el("tr", { dataset: { side } },
        el("td", {}, side), el("td", {}, String((view.indices[side] || []).length)),
        el("td", { class: "minutes" }, fmt((view.minutes || {})[side] ?? 0, 2)))))),
    (view.warnings || []).map((w) => el("div", { class: "warning split-warning", role: "alert" }, w)),
    el("table", { class: "data", id: "split-table" },
      el("thead", {}, el("tr", {}, ["#", "object", "side"].map((h) => el("th", {}, h)))),
      el("tbody", {}, episodes.map((ep) => el("tr", {},
        el("td", {}, String(ep.index)), el("td", {}, ep.object ?? "–"),
        el("td", { class: "side" }, sideOf[ep.index] ?? `excluded (${excluded[ep.index] ?? "not in split"})`))))));
}

async function loadFrozen() {
  clear(ui.result);
  clear(ui.audit);
  // The dataset's info says whether a split is frozen: no request that is bound to answer 404.
  const info = await api("GET", base());
  if (info.frozen_split) await showSplit(await api("GET", `${base()}/split`), "Frozen split");
  else ui.result.append(el("p", { class: "muted" }, "This dataset has no frozen split yet."));
}

async function preview() {
  await attempt(async () => showSplit(await api("POST", `${base()}/split/preview`, config()), "Preview"));
}

/** Freeze; when a different split is frozen already the server refuses (409) and the page asks first. */
async function freeze() {
  await attempt(async () => {
    let view;
    try {
      view = await api("PUT", `${base()}/split`, config());
    } catch (err) {
      if (!(err instanceof ApiError && err.status === 409 && err.message.includes("frozen split"))) throw err;
      if (!confirm(`${err.message.replace(/ \(send replace: true\)$/, "")}?`)) return;
      view = await api("PUT", `${base()}/split`, { ...config(), replace: true });
    }
    await showSplit(view, "Frozen split");
    toast(view.replaced ? `Split frozen; it replaced the split with digest ${view.replaced.slice(0, 12)}` : "Split frozen into the dataset");
  });
}

async function audit() {
  await attempt(async () => {
    clear(ui.audit, el("p", { class: "muted" }, "Auditing…"));
    const r = await api("GET", `${base()}/split/audit`);
    clear(ui.audit,
      el("h3", {}, "Leakage audit"),
      el("p", { id: "audit-result", class: r.n_pairs ? "" : "ok" },
        r.n_pairs ? `${r.n_pairs} near-duplicate frame pairs across sides (${Object.entries(r.pairs_by_sides).map(([k, v]) => `${k}: ${v}`).join(", ")})`
          : `clean: no near-duplicate frames across sides (${r.frames_compared} frames compared)`),
      r.pairs.length ? el("table", { class: "data" },
        el("thead", {}, el("tr", {}, ["side A", "episode/frame", "side B", "episode/frame", "distance"].map((h) => el("th", {}, h)))),
        el("tbody", {}, r.pairs.slice(0, 20).map((p) => el("tr", {}, el("td", {}, p.side_a), el("td", {}, `${p.episode_a}/${p.frame_a}`), el("td", {}, p.side_b), el("td", {}, `${p.episode_b}/${p.frame_b}`), el("td", {}, String(p.distance)))))) : null);
  });
}

export async function show(page) {
  ui.picker = await datasetPicker("splits.dataset", (name) => { dataset = name; attempt(loadFrozen); });
  dataset = ui.picker.value || null;
  ui.mode = el("select", { name: "mode" }, el("option", { value: "unit" }, "unit (diffusion_policy)"), el("option", { value: "stable" }, "stable (hash of uuid)"));
  ui.val = el("input", { type: "number", name: "val_ratio", min: 0, max: 0.99, step: 0.05, value: 0.1 });
  ui.test = el("input", { type: "number", name: "test_ratio", min: 0, max: 0.99, step: 0.05, value: 0 });
  ui.seed = el("input", { type: "number", name: "seed", min: 0, step: 1, value: 42 });
  ui.group = el("select", { name: "group_by" }, ["", "object", "session", "split_group", "operator"].map((g) => el("option", { value: g }, g || "episode")));
  ui.maxTrain = el("input", { type: "number", name: "max_train_episodes", min: 1, step: 1, placeholder: "all" });
  ui.result = el("div", { class: "panel", id: "split-result" });
  ui.audit = el("div", { id: "split-audit" });
  clear(page,
    el("div", { class: "toolbar" }, el("label", {}, "Dataset", ui.picker)),
    el("div", { class: "panel toolbar" },
      el("label", {}, "Mode", ui.mode), el("label", {}, "Val ratio", ui.val), el("label", {}, "Test ratio", ui.test),
      el("label", {}, "Seed", ui.seed), el("label", {}, "Group by", ui.group), el("label", {}, "Max train episodes", ui.maxTrain),
      el("button", { id: "preview-split", onclick: preview }, "Preview"),
      el("button", { class: "primary", id: "freeze-split", onclick: freeze }, "Freeze"),
      el("button", { id: "audit-split", onclick: audit }, "Audit leakage")),
    el("div", { class: "row" }, ui.result, ui.audit));
  if (dataset) await attempt(loadFrozen);
}

export function hide() {}

export function onKey() {
  return false;
}
