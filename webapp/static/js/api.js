// Shared helpers: the JSON API client, safe DOM building (text is always set with textContent, so
// labels and notes typed by users are shown escaped), toasts, and number formatting.

export class ApiError extends Error {
  constructor(status, detail) {
    super(detail);
    this.status = status;
  }
}

/** Call the API; resolves to the parsed JSON body, rejects with an ApiError carrying the server's detail. */
export async function api(method, path, body) {
  const init = { method, headers: {} };
  if (body !== undefined) {
    init.headers["Content-Type"] = "application/json";
    init.body = JSON.stringify(body);
  }
  const response = await fetch(path, init);
  const text = await response.text();
  let data = null;
  try { data = text ? JSON.parse(text) : null; } catch { data = { detail: text }; }
  if (!response.ok) throw new ApiError(response.status, (data && data.detail) || response.statusText);
  return data;
}

/** el("div", {class: "x", onclick: fn}, "text", child, ...): children strings become text nodes. */
export function el(tag, attrs = {}, ...children) {
  const node = document.createElement(tag);
  for (const [key, value] of Object.entries(attrs)) {
    if (value === undefined || value === null || value === false) continue;
    if (key.startsWith("on")) node.addEventListener(key.slice(2), value);
    else if (key === "class") node.className = value;
    else if (key === "dataset") Object.assign(node.dataset, value);
    else if (key in node && typeof value !== "string") node[key] = value;
    else node.setAttribute(key, value === true ? "" : value);
  }
  for (const child of children.flat()) {
    if (child === null || child === undefined || child === false) continue;
    node.append(child instanceof Node ? child : document.createTextNode(String(child)));
  }
  return node;
}

export function clear(node, ...children) {
  node.replaceChildren(...children.flat().filter((c) => c !== null && c !== undefined && c !== false));
  return node;
}

export function toast(message, { error = false, action = null, timeoutMs = 5000 } = {}) {
  const box = el("div", { class: error ? "toast error" : "toast", role: error ? "alert" : "status" }, message);
  if (action) box.append(el("button", { onclick: () => { action.fn(); box.remove(); } }, action.label));
  document.getElementById("toasts").append(box);
  setTimeout(() => box.remove(), timeoutMs);
}

/** Run an async action and show its error (if any) as a toast; returns its result or undefined. */
export async function attempt(fn) {
  try {
    return await fn();
  } catch (err) {
    toast(err.message || String(err), { error: true, timeoutMs: 8000 });
    return undefined;
  }
}

export function fmt(value, digits = 2) {
  if (value === null || value === undefined || Number.isNaN(value)) return "–";
  return Number(value).toFixed(digits);
}

export function duration(seconds) {
  if (seconds === null || seconds === undefined) return "–";
  const s = Math.round(seconds);
  if (s < 60) return `${s} s`;
  const m = Math.floor(s / 60);
  return m < 60 ? `${m} min ${s % 60} s` : `${Math.floor(m / 60)} h ${m % 60} min`;
}

/** A <select> of the datasets; keeps the choice in localStorage under `key`. */
export async function datasetPicker(key, onChange) {
  const select = el("select", { "aria-label": "Dataset", name: "dataset" });
  const names = (await api("GET", "/api/datasets")).map((d) => d.name);
  for (const name of names) select.append(el("option", { value: name }, name));
  const saved = localStorage.getItem(key);
  if (saved && names.includes(saved)) select.value = saved;
  select.addEventListener("change", () => { localStorage.setItem(key, select.value); onChange(select.value); });
  return select;
}

export function isTyping(event) {
  const t = event.target;
  return t && (t.tagName === "INPUT" || t.tagName === "TEXTAREA" || t.tagName === "SELECT" || t.isContentEditable);
}

export function wsUrl(path) {
  return `${location.protocol === "https:" ? "wss" : "ws"}://${location.host}${path}`;
}
