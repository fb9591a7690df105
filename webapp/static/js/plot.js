// A small line plot on a canvas (no library): several series over a shared x axis, optional cursor
// and shaded x-ranges (trim, invalid spans).

const COLORS = ["#1565c0", "#c62828", "#2e7d32", "#ef6c00", "#6a1b9a", "#00838f", "#5d4037", "#ad1457"];

export function color(i) {
  return COLORS[i % COLORS.length];
}

/**
 * series: [{name, x: [...], y: [...]}]; options: {cursor, shade: [[x0, x1, rgba]], logY, title}.
 * Null / non-finite y values leave gaps.
 */
export function plot(canvas, series, options = {}) {
  const dpr = window.devicePixelRatio || 1;
  const width = canvas.clientWidth || 560;
  const height = canvas.clientHeight || 200;
  canvas.width = width * dpr;
  canvas.height = height * dpr;
  const ctx = canvas.getContext("2d");
  ctx.scale(dpr, dpr);
  ctx.clearRect(0, 0, width, height);
  const pad = { l: 52, r: 8, t: 18, b: 20 };
  const tf = (v) => (options.logY ? (v > 0 ? Math.log10(v) : NaN) : v);
  let xs = [], ys = [];
  for (const s of series) {
    s.x.forEach((x, i) => {
      const y = tf(s.y[i]);
      if (Number.isFinite(x) && Number.isFinite(y)) { xs.push(x); ys.push(y); }
    });
  }
  ctx.font = "11px system-ui, sans-serif";
  ctx.fillStyle = "#66707c";
  if (options.title) ctx.fillText(options.title, pad.l, 12);
  if (!xs.length) { ctx.fillText("no data yet", pad.l + 8, height / 2); return; }
  let [x0, x1] = [Math.min(...xs), Math.max(...xs)];
  let [y0, y1] = [Math.min(...ys), Math.max(...ys)];
  if (x1 === x0) x1 = x0 + 1;
  if (y1 === y0) { y0 -= 0.5; y1 += 0.5; }
  const px = (x) => pad.l + ((x - x0) / (x1 - x0)) * (width - pad.l - pad.r);
  const py = (y) => height - pad.b - ((y - y0) / (y1 - y0)) * (height - pad.t - pad.b);
  for (const [a, b, rgba] of options.shade || []) {
    ctx.fillStyle = rgba;
    ctx.fillRect(px(a), pad.t, px(b) - px(a), height - pad.t - pad.b);
  }
  ctx.strokeStyle = "#d9dde3";
  ctx.strokeRect(pad.l, pad.t, width - pad.l - pad.r, height - pad.t - pad.b);
  ctx.fillStyle = "#66707c";
  const label = (v) => (options.logY ? `1e${v.toFixed(1)}` : Math.abs(v) >= 100 ? v.toFixed(0) : v.toPrecision(3));
  ctx.fillText(label(y1), 4, pad.t + 8);
  ctx.fillText(label(y0), 4, height - pad.b);
  ctx.fillText(String(+x0.toPrecision(4)), pad.l, height - 6);
  ctx.fillText(String(+x1.toPrecision(4)), width - pad.r - 40, height - 6);
  series.forEach((s, k) => {
    ctx.strokeStyle = s.color || color(k);
    ctx.lineWidth = 1.5;
    ctx.beginPath();
    let pen = false;
    s.x.forEach((x, i) => {
      const y = tf(s.y[i]);
      if (!Number.isFinite(x) || !Number.isFinite(y)) { pen = false; return; }
      if (pen) ctx.lineTo(px(x), py(y)); else ctx.moveTo(px(x), py(y));
      pen = true;
    });
    ctx.stroke();
    ctx.fillStyle = s.color || color(k);
    ctx.fillText(s.name, pad.l + 6 + 90 * k, pad.t + 12);
  });
  if (options.cursor !== undefined && options.cursor !== null) {
    ctx.strokeStyle = "#20262e";
    ctx.beginPath();
    ctx.moveTo(px(options.cursor), pad.t);
    ctx.lineTo(px(options.cursor), height - pad.b);
    ctx.stroke();
  }
}
