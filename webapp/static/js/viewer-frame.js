// Loaded into viser's page (the 3D view's iframe) by the relay, before viser's own code: renders on
// demand. viser's client (three.js through react-three-fiber) draws a frame on every animation frame,
// 60 times a second, even when nothing moves; without a GPU that is software WebGL on the CPU. Here
// requestAnimationFrame callbacks run only
//   - after a message from viser's server (a pose moved), at most `viewer.maxFps` a second (the live
//     rate, 10 by default);
//   - while the user drags, zooms or types in the view (up to 30 a second, and 1 s after, so camera
//     damping settles);
//   - never while the view is scrolled off screen or the tab is hidden.
// It also caps the pixel ratio at 1 (a cheaper default on high-DPI screens).
// localStorage "viewer.render" = "always" turns all of this off (what `bench dashboard` compares with).
(function () {
  "use strict";
  let store = {};
  try { store = window.localStorage; } catch (e) { store = {}; }
  if ((store.getItem && store.getItem("viewer.render")) === "always") return;
  const maxFps = Number(store.getItem && store.getItem("viewer.maxFps")) || 10;
  const INTERACTIVE_FPS = 30;
  const nativeRaf = window.requestAnimationFrame.bind(window);
  Object.defineProperty(window, "devicePixelRatio", { get: () => 1, configurable: true });

  const waiting = new Map();
  let nextId = 1;
  let lastFrame = 0;
  let changedUntil = performance.now() + 3000; // the first seconds: viser lays out its scene
  let interactUntil = 0;
  let onScreen = true;
  let timer = null;
  const stats = (window.unitViewer = { frames: 0, skippedWhileIdle: 0 });

  function due() {
    const now = performance.now();
    if (!onScreen || document.hidden || !waiting.size) return null;
    if (now < interactUntil) return Math.max(0, lastFrame + 1000 / INTERACTIVE_FPS - now);
    if (now < changedUntil) return Math.max(0, lastFrame + 1000 / maxFps - now);
    return null; // idle: wait for a change
  }

  function schedule() {
    if (timer !== null) return;
    const wait = due();
    if (wait === null) return;
    timer = setTimeout(() => nativeRaf((t) => {
      timer = null;
      lastFrame = performance.now();
      const callbacks = [...waiting.values()];
      waiting.clear();
      stats.frames += 1;
      for (const cb of callbacks) {
        try { cb(t); } catch (err) { setTimeout(() => { throw err; }); }
      }
      schedule();
    }), wait);
  }

  window.requestAnimationFrame = (cb) => { const id = nextId++; waiting.set(id, cb); schedule(); return id; };
  window.cancelAnimationFrame = (id) => { waiting.delete(id); };

  const changed = (ms) => { changedUntil = Math.max(changedUntil, performance.now() + ms); schedule(); };
  const interacted = () => { interactUntil = performance.now() + 1000; schedule(); };
  // Any message from viser's server may change the scene: render the next frame (and two more for it to settle).
  const NativeWebSocket = window.WebSocket;
  class RenderingWebSocket extends NativeWebSocket {
    constructor(...args) {
      super(...args);
      this.addEventListener("message", () => changed(3 * (1000 / maxFps)));
    }
  }
  window.WebSocket = RenderingWebSocket;
  for (const type of ["pointerdown", "pointermove", "wheel", "keydown", "touchstart", "touchmove"]) {
    window.addEventListener(type, (e) => { if (type !== "pointermove" || e.buttons) interacted(); }, { capture: true, passive: true });
  }
  window.addEventListener("resize", () => changed(500));
  document.addEventListener("visibilitychange", schedule);
  window.addEventListener("DOMContentLoaded", () => {
    // Inside an iframe, the observer's viewport is the top page's: off screen there means off screen.
    new IntersectionObserver((entries) => {
      onScreen = entries.some((e) => e.isIntersecting);
      if (onScreen) changed(500);
    }).observe(document.body);
  });
})();
