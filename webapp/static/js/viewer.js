// The viser 3D view, embedded with an iframe. viser listens on the server's loopback only; the service
// relays it at a same-origin path (info.path, "/viewer/"), behind the same access token as the API.
// It can be hidden (remembered across pages): without a GPU the browser renders WebGL in software,
// which costs a laptop's CPU. Shown, it renders on demand (viewer-frame.js, loaded into viser's page by
// the relay): when the scene changes, at most at the live rate, never while off screen or hidden.

import { api, el } from "./api.js";

const KEY = "viewer.hidden";

/** A panel body showing the 3D view in `mode` ("live" or "episode"), with a Hide/Show toggle. */
export async function viewerFrame(mode) {
  let info;
  try {
    info = await api("GET", "/api/viewer");
    if (mode === "live") await api("POST", "/api/viewer/live");
  } catch (err) {
    const note = el("p", { class: "muted", id: `viewer-note-${mode}` }, `3D view unavailable: ${err.message}`);
    if (err.status === 503 && /starting/.test(err.message)) {  // the devices come up after the page
      const box = el("div", {}, note);
      setTimeout(async () => { if (box.isConnected) box.replaceWith(await viewerFrame(mode)); }, 3000);
      return box;
    }
    return note;
  }
  const src = info.path;
  const box = el("div", { class: "viewer-box" });
  const toggle = el("button", { class: "viewer-toggle", id: `viewer-toggle-${mode}` });
  const render = () => {
    const hidden = localStorage.getItem(KEY) === "1";
    toggle.textContent = hidden ? "Show 3D view" : "Hide 3D view";
    if (hidden) { box.replaceChildren(el("p", { class: "muted" }, "3D view hidden.")); return; }
    const frame = el("iframe", { class: "viewer", src, title: "3D view", id: `viewer-${mode}` });
    // Tell the view when it is on screen: off screen it draws nothing (viewer-frame.js).
    let visible = true;
    const tell = () => { try { frame.contentWindow.unitViewerOnScreen?.(visible); } catch { /* not loaded yet */ } };
    new IntersectionObserver((entries) => { visible = entries.some((e) => e.isIntersecting); tell(); }).observe(frame);
    frame.addEventListener("load", tell);
    box.replaceChildren(frame);
  };
  toggle.addEventListener("click", () => {
    localStorage.setItem(KEY, localStorage.getItem(KEY) === "1" ? "0" : "1");
    render();
  });
  render();
  return el("div", {}, toggle, box);
}
