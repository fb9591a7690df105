// A small line plot on a canvas (no library): several series over a shared x axis, labelled axes with
// ticks (decades on a log axis), markers where a series has lone points (a metric evaluated once),
// shaded x-ranges (trim, invalid spans, untracked frames), a cursor, hover values, zoom (drag a range;
// double-click resets) and PNG export.

const COLORS = ["#1565c0", "#c62828", "#2e7d32", "#ef6c00", "#6a1b9a", "#00838f", "#5d4037", "#ad1457"];
const PAD = { l: 58, r: 10, t: 22, b: 34 };

export function color(i) {
  return COLORS[i % COLORS.length];
}

/** Round tick values covering [lo, hi] (about n of them). */
export function linearTicks(lo, hi, n = 5) {
  const span = hi - lo;
  if (!(span > 0)) return [lo];
  const raw = span / n;
  const mag = 10 ** Math.floor(Math.log10(raw));
  const step = [1, 2, 5, 10].map((m) => m * mag).find((s) => s >= raw) || raw;
  const out = [];
  for (let v = Math.ceil(lo / step) * step; v <= hi + step * 1e-9; v += step) out.push(+v.toPrecision(12));
  return out;
}

/** Ticks of a log axis, in log10 units: every decade in range (every 2nd, 3rd ... when there are many);
 * for a range under one decade, 2x and 5x steps too. */
export function logTicks(lo, hi) {
  const first = Math.ceil(lo - 1e-9);
  const last = Math.floor(hi + 1e-9);
  if (last - first >= 1) {
    const every = Math.max(1, Math.ceil((last - first + 1) / 6));
    const out = [];
    for (let k = first; k <= last; k += every) out.push(k);
    return out;
  }
  const out = [];
  for (let k = Math.floor(lo); k <= Math.ceil(hi); k++) for (const m of [1, 2, 5]) {
    const v = k + Math.log10(m);
    if (v >= lo - 1e-9 && v <= hi + 1e-9) out.push(v);
  }
  return out.length ? out : [lo, hi];
}

/** A tick label: 10^k as a plain number when short (0.01, 100), else 1e-5. */
export function formatTick(v, log = false) {
  const value = log ? 10 ** v : v;
  if (value === 0) return "0";
  const a = Math.abs(value);
  if (a >= 1e5 || a < 1e-3) return value.toExponential(0).replace("e+", "e");
  return String(+value.toPrecision(3));
}

/**
 * series: [{name, x: [...], y: [...], color}]; options: {cursor, shade: [[x0, x1, rgba]], logY, title,
 * xLabel, yLabel, xRange: [x0, x1] (zoom)}. Null / non-finite y values leave gaps; a point with no
 * neighbour is drawn as a dot. Returns the mapping {px, py, x0, x1, ...} for hover and zoom.
 */
export function plot(canvas, series, options = {}) {
  const dpr = window.devicePixelRatio || 1;
  const width = canvas.clientWidth || 560;
  const height = canvas.clientHeight || 200;
  canvas.width = width * dpr;
  canvas.height = height * dpr;
  const ctx = canvas.getContext("2d");
  ctx.scale(dpr, dpr);
  ctx.fillStyle = "#fff";
  ctx.fillRect(0, 0, width, height);
  const logY = Boolean(options.logY);
  const tf = (v) => (v === null || v === undefined ? NaN : logY ? (v > 0 ? Math.log10(v) : NaN) : Number(v));
  const range = options.xRange;
  const inRange = (x) => !range || (x >= range[0] && x <= range[1]);
  const xs = [], ys = [];
  for (const s of series) s.x.forEach((x, i) => {
    const y = tf(s.y[i]);
    if (Number.isFinite(x) && Number.isFinite(y) && inRange(x)) { xs.push(x); ys.push(y); }
  });
  ctx.font = "11px system-ui, sans-serif";
  ctx.fillStyle = "#66707c";
  if (options.title) ctx.fillText(options.title, PAD.l, 13);
  if (!xs.length) { ctx.fillText("no data yet", PAD.l + 8, height / 2); return null; }
  let [x0, x1] = range ? [...range] : [Math.min(...xs), Math.max(...xs)];
  let [y0, y1] = [Math.min(...ys), Math.max(...ys)];
  if (x1 === x0) { x0 -= 0.5; x1 += 0.5; }
  if (y1 === y0) { y0 -= logY ? 0.5 : Math.abs(y0) * 0.1 || 0.5; y1 += logY ? 0.5 : Math.abs(y1) * 0.1 || 0.5; }
  const margin = (y1 - y0) * 0.05;
  y0 -= margin; y1 += margin;
  const w = width - PAD.l - PAD.r, h = height - PAD.t - PAD.b;
  const px = (x) => PAD.l + ((x - x0) / (x1 - x0)) * w;
  const py = (y) => PAD.t + h - ((y - y0) / (y1 - y0)) * h;
  ctx.save();
  ctx.beginPath();
  ctx.rect(PAD.l, PAD.t, w, h);
  ctx.clip();
  for (const [a, b, rgba] of options.shade || []) {
    ctx.fillStyle = rgba;
    ctx.fillRect(px(a), PAD.t, Math.max(1, px(b) - px(a)), h);
  }
  ctx.restore();
  // Grid and ticks.
  ctx.strokeStyle = "#eef0f3";
  ctx.fillStyle = "#66707c";
  ctx.textAlign = "right";
  for (const t of logY ? logTicks(y0, y1) : linearTicks(y0, y1)) {
    ctx.beginPath(); ctx.moveTo(PAD.l, py(t)); ctx.lineTo(PAD.l + w, py(t)); ctx.stroke();
    ctx.fillText(formatTick(t, logY), PAD.l - 4, py(t) + 3);
  }
  ctx.textAlign = "center";
  for (const t of linearTicks(x0, x1, Math.max(2, Math.floor(w / 80)))) {
    ctx.beginPath(); ctx.moveTo(px(t), PAD.t); ctx.lineTo(px(t), PAD.t + h); ctx.stroke();
    ctx.fillText(formatTick(t), px(t), PAD.t + h + 13);
  }
  ctx.strokeStyle = "#c3c9d1";
  ctx.strokeRect(PAD.l, PAD.t, w, h);
  if (options.xLabel) ctx.fillText(options.xLabel, PAD.l + w / 2, height - 4);
  if (options.yLabel) {
    ctx.save();
    ctx.translate(11, PAD.t + h / 2);
    ctx.rotate(-Math.PI / 2);
    ctx.fillText(options.yLabel + (logY ? " (log)" : ""), 0, 0);
    ctx.restore();
  }
  ctx.textAlign = "left";
  ctx.save();
  ctx.beginPath();
  ctx.rect(PAD.l, PAD.t, w, h);
  ctx.clip();
  series.forEach((s, k) => {
    const c = s.color || color(k);
    ctx.strokeStyle = c;
    ctx.fillStyle = c;
    ctx.lineWidth = 1.5;
    const pts = s.x.map((x, i) => [x, tf(s.y[i])]);
    const ok = pts.map(([x, y]) => Number.isFinite(x) && Number.isFinite(y));
    ctx.beginPath();
    pts.forEach(([x, y], i) => {
      if (!ok[i]) return;
      if (i > 0 && ok[i - 1]) ctx.lineTo(px(x), py(y)); else ctx.moveTo(px(x), py(y));
    });
    ctx.stroke();
    pts.forEach(([x, y], i) => {  // lone points (a metric logged once, a frame between gaps)
      if (ok[i] && !ok[i - 1] && !ok[i + 1]) { ctx.beginPath(); ctx.arc(px(x), py(y), 3, 0, 2 * Math.PI); ctx.fill(); }
    });
  });
  ctx.restore();
  let lx = PAD.l + 6;
  series.forEach((s, k) => {
    ctx.fillStyle = s.color || color(k);
    ctx.fillText(s.name, lx, PAD.t + 12);
    lx += ctx.measureText(s.name).width + 14;
  });
  if (options.cursor !== undefined && options.cursor !== null && Number.isFinite(options.cursor)) {
    ctx.strokeStyle = "#20262e";
    ctx.beginPath();
    ctx.moveTo(px(options.cursor), PAD.t);
    ctx.lineTo(px(options.cursor), PAD.t + h);
    ctx.stroke();
  }
  return { px, py, x0, x1, y0, y1, logY, left: PAD.l, right: PAD.l + w, width, height };
}

/**
 * An interactive plot: hover shows the values at the nearest x in `tip` (an element), dragging selects
 * an x range to zoom into, double-click resets. draw(series, options) redraws; png() is a data URL.
 */
export class Plot {
  constructor(canvas, tip) {
    this.canvas = canvas;
    this.tip = tip;
    this.series = [];
    this.options = {};
    this.zoom = null;
    this.map = null;
    this.dragFrom = null;
    canvas.addEventListener("mousemove", (e) => this.hover(e));
    canvas.addEventListener("mouseleave", () => { if (this.tip) this.tip.hidden = true; });
    canvas.addEventListener("mousedown", (e) => { this.dragFrom = this.xAt(e); });
    canvas.addEventListener("mouseup", (e) => {
      const to = this.xAt(e);
      if (this.dragFrom !== null && to !== null && Math.abs(to - this.dragFrom) > 1e-9 && this.map
          && Math.abs(this.map.px(to) - this.map.px(this.dragFrom)) > 6) {
        this.zoom = [Math.min(this.dragFrom, to), Math.max(this.dragFrom, to)];
        this.redraw();
      }
      this.dragFrom = null;
    });
    canvas.addEventListener("dblclick", () => { this.zoom = null; this.redraw(); });
  }

  draw(series, options = {}) {
    this.series = series;
    this.options = options;
    this.redraw();
  }

  redraw() {
    this.canvas.plotData = { series: this.series, options: this.options }; // what is drawn (tests read it)
    this.map = plot(this.canvas, this.series, { ...this.options, xRange: this.zoom || undefined });
    this.canvas.dataset.zoomed = this.zoom ? "1" : "";
  }

  xAt(event) {
    if (!this.map) return null;
    const r = this.canvas.getBoundingClientRect();
    const fx = (event.clientX - r.left - this.map.left) / (this.map.right - this.map.left);
    return this.map.x0 + Math.max(0, Math.min(1, fx)) * (this.map.x1 - this.map.x0);
  }

  /** The values of each series at the sample nearest to x. */
  valuesAt(x) {
    return this.series.map((s) => {
      let best = -1;
      s.x.forEach((v, i) => { if (best < 0 || Math.abs(v - x) < Math.abs(s.x[best] - x)) best = i; });
      return best < 0 ? null : { name: s.name, x: s.x[best], y: s.y[best] };
    }).filter(Boolean);
  }

  hover(event) {
    if (!this.tip || !this.map) return;
    const x = this.xAt(event);
    const values = this.valuesAt(x);
    if (!values.length) { this.tip.hidden = true; return; }
    const unit = this.options.xUnit ? ` ${this.options.xUnit}` : "";
    const fmtV = (v) => (v === null || v === undefined || Number.isNaN(v) ? "–" : String(+Number(v).toPrecision(4)));
    this.tip.textContent = `${this.options.xName || "x"} ${fmtV(values[0].x)}${unit}: ` + values.map((v) => `${v.name} ${fmtV(v.y)}`).join(", ");
    this.tip.hidden = false;
  }

  png() {
    return this.canvas.toDataURL("image/png");
  }
}

/** Save a canvas as PNG through a download link. */
export function savePng(canvas, name) {
  const a = document.createElement("a");
  a.href = canvas.toDataURL("image/png");
  a.download = name;
  document.body.append(a);
  a.click();
  a.remove();
}
