// The live view client of WS /ws/live (format: unit_collect/app/service/hub.py). Binary messages are
// [uint32 LE header length][JSON header][JPEG]; text messages are JSON status updates.
// Each decoded frame's capture-to-display latency (host clock; same machine in the benchmark) is kept
// in window.unitLive.latencies_ms, which `unit-collect bench dashboard` reads through Playwright.

import { wsUrl } from "./api.js";

const MAX_SAMPLES = 5000;

window.unitLive = window.unitLive || { latencies_ms: [], frames: 0 };

export class LiveView {
  /** canvas: where frames are drawn; onFrame(header), onStatus(status) callbacks. */
  constructor(canvas, { onFrame = () => {}, onStatus = () => {} } = {}) {
    this.canvas = canvas;
    this.ctx = canvas.getContext("2d");
    this.onFrame = onFrame;
    this.onStatus = onStatus;
    this.decoding = false;
    this.pending = null;
    this.closed = false;
    this.connect();
  }

  connect() {
    if (this.closed) return;
    const ws = new WebSocket(wsUrl("/ws/live"));
    ws.binaryType = "arraybuffer";
    ws.onmessage = (event) => {
      if (typeof event.data === "string") {
        const message = JSON.parse(event.data);
        if (message.type === "status") this.onStatus(message.recording);
      } else {
        this.pending = event.data; // only the newest frame is decoded; older ones are skipped
        if (!this.decoding) this.decodeNext();
      }
    };
    ws.onclose = () => { if (!this.closed) setTimeout(() => this.connect(), 1000); };
    this.ws = ws;
  }

  async decodeNext() {
    while (this.pending) {
      const buffer = this.pending;
      this.pending = null;
      this.decoding = true;
      try {
        const n = new DataView(buffer).getUint32(0, true);
        const header = JSON.parse(new TextDecoder().decode(new Uint8Array(buffer, 4, n)));
        const blob = new Blob([new Uint8Array(buffer, 4 + n)], { type: "image/jpeg" });
        const bitmap = await createImageBitmap(blob);
        if (this.canvas.width !== bitmap.width) {
          this.canvas.width = bitmap.width;
          this.canvas.height = bitmap.height;
        }
        this.ctx.drawImage(bitmap, 0, 0);
        bitmap.close();
        const nowMs = performance.timeOrigin + performance.now();
        const stats = window.unitLive;
        stats.frames += 1;
        if (stats.latencies_ms.length < MAX_SAMPLES) stats.latencies_ms.push(nowMs - header.t * 1000);
        this.onFrame(header);
      } catch (err) {
        console.warn("live frame dropped:", err);
      } finally {
        this.decoding = false;
      }
    }
  }

  close() {
    this.closed = true;
    if (this.ws) this.ws.close();
  }
}
