// The page shell: hash routing between the four pages, global keyboard shortcuts, the health line.

import { api, attempt, clear, el, isTyping, toast } from "./api.js";
import * as collect from "./collect.js";
import * as episodes from "./episodes.js";
import * as jobs from "./jobs.js";
import * as splits from "./splits.js";

const PAGES = { collect, episodes, splits, jobs };
const ORDER = ["collect", "episodes", "splits", "jobs"];
let active = null;

async function route() {
  const name = location.hash.slice(1).split("/")[0] || "collect";
  const page = PAGES[name] ? name : "collect";
  if (active === page) {
    if (PAGES[page].onHash) PAGES[page].onHash(); // e.g. #jobs/ID: another job on the same page
    return;
  }
  if (active) {
    PAGES[active].hide();
    const old = document.getElementById(`page-${active}`);
    old.hidden = true;
    old.replaceChildren(); // one page in the DOM at a time: no duplicate ids, no hidden live views
  }
  active = page;
  for (const a of document.querySelectorAll("nav a")) a.classList.toggle("active", a.dataset.page === page);
  const section = document.getElementById(`page-${page}`);
  section.hidden = false;
  document.body.dataset.page = page;
  delete document.body.dataset.ready;
  await attempt(() => PAGES[page].show(section));
  document.body.dataset.ready = page; // tests and screenshots wait for this
}

let hints = [];

/** Setup problems the server found (e.g. datasets outside DATA_DIR/datasets/), above every page.
 * Dismiss hides them for this tab until they change (sessionStorage keeps that across reloads). */
function showHints(latest) {
  hints = latest;
  const box = document.getElementById("hints");
  box.hidden = !hints.length || sessionStorage.getItem("hints.dismissed") === JSON.stringify(hints);
  clear(box.querySelector("ul"), hints.map((h) => el("li", {}, h)));
}

/** Work the server does in the background (e.g. the demo dataset being written), with its progress. */
function showTasks(tasks) {
  const box = document.getElementById("tasks");
  box.hidden = !tasks.length;
  clear(box, tasks.map((t) => el("div", { class: "task" },
    el("span", {}, `${t.title}: ${t.done} of ${t.total}`), el("progress", { max: t.total, value: t.done }),
    el("span", { class: "muted" }, t.detail || ""))));
}

let unreachableSince = null;

/** The red banner while the server does not answer (it goes when the server is back). */
function reachable(ok, why = "") {
  const banner = document.getElementById("unreachable");
  if (ok) {
    if (unreachableSince !== null) toast("The server answers again");
    unreachableSince = null;
    banner.hidden = true;
    return;
  }
  unreachableSince = unreachableSince ?? Date.now();
  banner.hidden = false;
  banner.querySelector("span").textContent = `Server unreachable since ${new Date(unreachableSince).toLocaleTimeString()}: ${why}. ` +
    "Is `unit-collect serve` still running? This page retries every 3 s; nothing you did here is lost on the server.";
}

async function health() {
  try {
    const h = await api("GET", "/api/health");
    reachable(true);
    showHints(h.hints || []);
    showTasks(h.tasks || []);
    if (active === "collect" && h.status !== "starting") return; // the Collect page's line is live
    document.getElementById("health").textContent = h.status === "starting" ? "starting the sensor and the 3D view…"
      : h.recording ? h.recording.line : `sensor: ${h.sensor.detail || "none"}`;
  } catch (err) {
    reachable(!(err instanceof TypeError || (err.status && err.status >= 502)), err.message);
  }
}

document.addEventListener("keydown", (event) => {
  if (isTyping(event) || event.ctrlKey || event.metaKey || event.altKey) return;
  // A dialog (the ? help) owns the keyboard: Esc closes it, and no page shortcut fires behind it.
  if (document.querySelector("dialog[open]")) return;
  const n = Number(event.key);
  if (n >= 1 && n <= ORDER.length) {
    location.hash = ORDER[n - 1];
  } else if (event.key === "?") {
    document.getElementById("help").showModal();
  } else if (active && PAGES[active].onKey(event)) {
    event.preventDefault();
  }
});

document.getElementById("help-button").addEventListener("click", () => document.getElementById("help").showModal());
document.getElementById("hints-close").addEventListener("click", () => {
  sessionStorage.setItem("hints.dismissed", JSON.stringify(hints));
  document.getElementById("hints").hidden = true;
});
window.addEventListener("hashchange", route);
route();
health();
setInterval(health, 3000);
