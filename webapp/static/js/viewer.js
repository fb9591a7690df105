// The viser 3D view, embedded with an iframe (viser runs its own server on the port next to the API's).

import { api, el } from "./api.js";

/** An iframe showing the 3D view in `mode` ("live" or "episode"), or a note when the viewer is off. */
export async function viewerFrame(mode) {
  let info;
  try {
    info = await api("GET", "/api/viewer");
    if (mode === "live") await api("POST", "/api/viewer/live");
  } catch (err) {
    return el("p", { class: "muted" }, `3D view unavailable: ${err.message}`);
  }
  const src = `${location.protocol}//${location.hostname}:${info.port}/`;
  return el("iframe", { class: "viewer", src, title: "3D view", id: `viewer-${mode}` });
}
