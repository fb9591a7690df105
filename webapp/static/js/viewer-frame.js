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
  // The scene gets the whole view: in a view this small viser lays its control panel (which holds only
  // viser's own defaults here) over the right half, and its notices (e.g. "Software WebGL rendering
  // detected") over the top; the dashboard says what matters itself.
  const style = document.createElement("style");
  style.textContent = ".mantine-Paper-root:has(.mantine-ScrollArea-root), .mantine-Notifications-root { display: none !important; }";
  document.head.append(style);

  let store = {};
  try { store = window.localStorage; } catch (e) { store = {}; }
  const stats = (window.unitViewer = { frames: 0, messages: 0, mode: "demand" });
  const counted = () => { stats.messages += 1; };
  if ((store.getItem && store.getItem("viewer.render")) === "always") {
    stats.mode = "always";
    watchMessages(counted);
    return;
  }
  const maxFps = Number(store.getItem && store.getItem("viewer.maxFps")) || 10;
  const INTERACTIVE_FPS = 30;
  Object.defineProperty(window, "devicePixelRatio", { get: () => 1, configurable: true });

  const waiting = new Map();
  let nextId = 1;
  let lastFrame = 0;
  let changedUntil = performance.now() + 3000; // the first seconds: viser lays out its scene
  let interactUntil = 0;
  let onScreen = true;
  let timer = null;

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
    // A timer, not the browser's own animation frame: Chrome may hold an iframe's animation frames back
    // (a busy machine, a page it deems idle), and a frame that never comes would stop the view for good.
    timer = setTimeout(() => {
      timer = null;
      const callbacks = [...waiting.values()];
      waiting.clear();
      stats.frames += 1;
      const t = performance.now();
      for (const cb of callbacks) {
        try { cb(t); } catch (err) { setTimeout(() => { throw err; }); }
      }
      // The next frame waits a full period after this one ended: a slow (software) frame never takes
      // the whole page's time, so the live image and the page's own work keep their share.
      lastFrame = performance.now();
      schedule();
    }, wait);
  }

  window.requestAnimationFrame = (cb) => { const id = nextId++; waiting.set(id, cb); schedule(); return id; };
  window.cancelAnimationFrame = (id) => { waiting.delete(id); };

  const changed = (ms) => { changedUntil = Math.max(changedUntil, performance.now() + ms); schedule(); };
  const interacted = () => { interactUntil = performance.now() + 1000; schedule(); };
  // Any message from viser's server may change the scene: render the next frames (three, to settle).
  // viser reads its WebSocket in a Web Worker that posts each message to the page, so both are watched.
  watchMessages(() => { counted(); changed(3 * (1000 / maxFps)); });
  for (const type of ["pointerdown", "pointermove", "wheel", "keydown", "touchstart", "touchmove"]) {
    window.addEventListener(type, (e) => { if (type !== "pointermove" || e.buttons) interacted(); }, { capture: true, passive: true });
  }
  window.addEventListener("resize", () => changed(500));
  document.addEventListener("visibilitychange", schedule);
  window.addEventListener("load", () => changed(2000)); // viser's bundle takes a while to start
  // The dashboard's page watches the iframe (it knows where the frame is on its screen) and says so.
  window.unitViewerOnScreen = (visible) => {
    onScreen = Boolean(visible);
    if (onScreen) changed(500);
  };

  /** Call `fn` on every message viser's client receives (its WebSocket is read in a Web Worker that
   * posts each message to the page, so both are watched). */
  function watchMessages(fn) {
    for (const name of ["WebSocket", "Worker"]) {
      const Native = window[name];
      if (!Native) continue;
      window[name] = class extends Native {
        constructor(...args) {
          super(...args);
          this.addEventListener("message", fn);
        }
      };
    }
  }
})();
