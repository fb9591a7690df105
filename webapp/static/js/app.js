// The page shell: hash routing between the four pages, global keyboard shortcuts, the health line.

import { api, attempt, clear, el, isTyping } from "./api.js";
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
  if (active === page) return;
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

async function health() {
  try {
    const h = await api("GET", "/api/health");
    showHints(h.hints || []);
    if (active === "collect") return; // the Collect page keeps the line live over its WebSocket
    document.getElementById("health").textContent = h.recording ? h.recording.line : `sensor: ${h.sensor.detail || "none"}`;
  } catch (err) {
    if (active !== "collect") document.getElementById("health").textContent = `server unreachable: ${err.message}`;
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
