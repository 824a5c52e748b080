// Figures of a finished run or a recording, drawn from the recording file itself (the same rows
// the report reads): the measured tip path over the reference (top view), tip error and Θ over
// run time with the trials overlaid, and for suction runs the removed fraction over time.
// Plain SVG (no library): light, crisp at any size, and downloadable as SVG or PNG.
import { h, fmtNum, saveBlob } from "./util.js";

const NS = "http://www.w3.org/2000/svg";
const TRIAL_COLOURS = ["#0b7a75", "#c2410c", "#6d28d9", "#b91c1c", "#2563eb", "#15803d", "#a16207", "#be185d"];
const REF_COLOUR = "#64748b";

/** JSON lines of a recording -> {header, ticks, events, end}. Incomplete last lines are skipped. */
export function parseRecording(text) {
  const out = { header: null, ticks: [], events: [], end: null };
  for (const line of text.split("\n")) {
    if (!line) continue;
    let r;
    try { r = JSON.parse(line); } catch { continue; }
    if (r.type === "header") out.header = r;
    else if (r.type === "tick") out.ticks.push(r);
    else if (r.type === "event") out.events.push(r);
    else if (r.type === "end") out.end = r;
  }
  return out;
}

/** Per-trial series of one run: tracked ticks only (trajectory), or every tick of a suction run. */
export function runSeries(rec) {
  const run = (rec.header && rec.header.run) || {};
  const kind = run.kind || "trajectory";
  const byTrial = new Map();
  let t0 = null;
  for (const k of rec.ticks) {
    if (run.run_id && k.run_id !== run.run_id) continue;
    if (kind !== "suction" && k.phase !== "track") continue;
    if (kind === "suction" && t0 === null) t0 = k.t_s;
    const trial = k.trial || 1;
    if (!byTrial.has(trial)) byTrial.set(trial, { trial, t: [], tip: [], des: [], err: [], theta: [], removed: [] });
    const s = byTrial.get(trial);
    s.t.push(kind === "suction" ? k.t_s - t0 : k.run_t_s);
    s.tip.push([k.tip_x_mm, k.tip_y_mm]);
    s.des.push([k.des_x_mm, k.des_y_mm]);
    s.err.push(k.error_mm);
    s.theta.push(k.theta_deg);
    s.removed.push(k.suction_fraction_removed ?? null);
  }
  const ref = Array.isArray(run.points_mm) ? run.points_mm.map((p) => [p[0], p[1]]) : null;
  return { kind, name: run.name || "run", runId: run.run_id, loop: run.loop, reference: ref,
    trials: Array.from(byTrial.values()).sort((a, b) => a.trial - b.trial), end: rec.end };
}

// ---- a small SVG plotter --------------------------------------------------------------
function el(tag, attrs = {}, text) {
  const e = document.createElementNS(NS, tag);
  for (const [k, v] of Object.entries(attrs)) e.setAttribute(k, String(v));
  if (text !== undefined) e.textContent = text;
  return e;
}
function niceStep(span, n = 5) {
  const raw = span / n, p = 10 ** Math.floor(Math.log10(Math.max(raw, 1e-12))), m = raw / p;
  return (m <= 1 ? 1 : m <= 2 ? 2 : m <= 5 ? 5 : 10) * p;
}
function extent(lines, i) {
  let lo = Infinity, hi = -Infinity;
  for (const l of lines) for (const p of l.pts) if (Number.isFinite(p[i])) { lo = Math.min(lo, p[i]); hi = Math.max(hi, p[i]); }
  if (!Number.isFinite(lo)) return [0, 1];
  if (hi - lo < 1e-9) { lo -= 0.5; hi += 0.5; }
  return [lo, hi];
}

/** An SVG line plot. lines: [{pts:[[x,y]], color, dash, width, label}] */
export function svgPlot({ width = 520, height = 240, lines, xlabel, ylabel, equal = false, yFrom0 = false, title }) {
  const pad = { l: 46, r: 10, t: 8, b: 34 };
  let [x0, x1] = extent(lines, 0), [y0, y1] = extent(lines, 1);
  if (yFrom0) y0 = Math.min(0, y0);
  const mx = (x1 - x0) * 0.04, my = (y1 - y0) * 0.06;
  x0 -= mx; x1 += mx; y0 -= yFrom0 && y0 === 0 ? 0 : my; y1 += my;
  const pw = width - pad.l - pad.r, ph = height - pad.t - pad.b;
  if (equal) { // same mm per pixel on both axes (a top view must not distort the path)
    const s = Math.max((x1 - x0) / pw, (y1 - y0) / ph);
    const cx = (x0 + x1) / 2, cy = (y0 + y1) / 2;
    x0 = cx - (s * pw) / 2; x1 = cx + (s * pw) / 2; y0 = cy - (s * ph) / 2; y1 = cy + (s * ph) / 2;
  }
  const X = (x) => pad.l + ((x - x0) / (x1 - x0)) * pw, Y = (y) => pad.t + ph - ((y - y0) / (y1 - y0)) * ph;
  const svg = el("svg", { xmlns: NS, viewBox: `0 0 ${width} ${height}`, width, height, role: "img",
    "font-family": "system-ui, sans-serif", "font-size": 11 });
  if (title) svg.append(el("title", {}, title));
  svg.append(el("rect", { x: 0, y: 0, width, height, fill: "#ffffff" }));
  const grid = el("g", { stroke: "#e3e9ef", "stroke-width": 1 }), labels = el("g", { fill: "#465665" });
  const sx = niceStep(x1 - x0), sy = niceStep(y1 - y0, 4);
  for (let v = Math.ceil(x0 / sx) * sx; v <= x1 + 1e-9; v += sx) {
    grid.append(el("line", { x1: X(v), x2: X(v), y1: pad.t, y2: pad.t + ph }));
    labels.append(el("text", { x: X(v), y: pad.t + ph + 14, "text-anchor": "middle" }, fmtTick(v, sx)));
  }
  for (let v = Math.ceil(y0 / sy) * sy; v <= y1 + 1e-9; v += sy) {
    grid.append(el("line", { x1: pad.l, x2: pad.l + pw, y1: Y(v), y2: Y(v) }));
    labels.append(el("text", { x: pad.l - 5, y: Y(v) + 4, "text-anchor": "end" }, fmtTick(v, sy)));
  }
  labels.append(el("text", { x: pad.l + pw / 2, y: height - 4, "text-anchor": "middle" }, xlabel));
  labels.append(el("text", { x: 12, y: pad.t + ph / 2, "text-anchor": "middle", transform: `rotate(-90 12 ${pad.t + ph / 2})` }, ylabel));
  svg.append(grid, labels);
  const clip = `clip${Math.random().toString(36).slice(2, 8)}`;
  const defs = el("defs"); const cp = el("clipPath", { id: clip });
  cp.append(el("rect", { x: pad.l, y: pad.t, width: pw, height: ph })); defs.append(cp); svg.append(defs);
  const g = el("g", { "clip-path": `url(#${clip})`, fill: "none", "stroke-linejoin": "round" });
  for (const l of lines) {
    let d = "", pen = false;
    for (const p of l.pts) {
      if (!Number.isFinite(p[0]) || !Number.isFinite(p[1])) { pen = false; continue; }
      d += `${pen ? "L" : "M"}${X(p[0]).toFixed(1)} ${Y(p[1]).toFixed(1)}`;
      pen = true;
    }
    const path = el("path", { d, stroke: l.color, "stroke-width": l.width || 1.5 });
    if (l.dash) path.setAttribute("stroke-dasharray", l.dash);
    if (l.label) path.setAttribute("data-label", l.label);
    path.setAttribute("data-n", String(l.pts.length));
    g.append(path);
  }
  svg.append(g);
  svg.append(el("rect", { x: pad.l + 0.5, y: pad.t + 0.5, width: pw, height: ph, fill: "none", stroke: "#465665" }));
  return svg;
}
function fmtTick(v, step) {
  const d = step >= 1 ? 0 : Math.min(3, Math.ceil(-Math.log10(step)));
  return (Math.abs(v) < step * 1e-6 ? 0 : v).toFixed(d);
}

// ---- downloads -----------------------------------------------------------------------------
function svgText(svg) { return new XMLSerializer().serializeToString(svg); }
export function downloadSvg(svg, name) { saveBlob(new Blob([svgText(svg)], { type: "image/svg+xml" }), `${name}.svg`); }
export async function svgToPngBlob(svg, scale = 2) {
  const w = Number(svg.getAttribute("width")), hh = Number(svg.getAttribute("height"));
  const url = URL.createObjectURL(new Blob([svgText(svg)], { type: "image/svg+xml" }));
  try {
    const img = new Image();
    await new Promise((ok, bad) => { img.onload = ok; img.onerror = () => bad(new Error("SVG did not render")); img.src = url; });
    const c = document.createElement("canvas");
    c.width = w * scale; c.height = hh * scale;
    const g = c.getContext("2d");
    g.scale(scale, scale);
    g.drawImage(img, 0, 0, w, hh);
    return await new Promise((ok) => c.toBlob(ok, "image/png"));
  } finally { URL.revokeObjectURL(url); }
}

function figure(id, caption, svg, legend, fileBase, app) {
  const png = h("button", { class: "btn small subtle", type: "button", "data-local": "", "data-dl": "png",
    title: "Download this figure as PNG",
    onclick: async () => { try { saveBlob(await svgToPngBlob(svg), `${fileBase}.png`); } catch (e) { app.error(e, "PNG download"); } } }, "PNG");
  const svgBtn = h("button", { class: "btn small subtle", type: "button", "data-local": "", "data-dl": "svg",
    title: "Download this figure as SVG (vector, for papers)", onclick: () => downloadSvg(svg, fileBase) }, "SVG");
  const f = h("figure", { class: "plot", "data-plot": id },
    h("figcaption", {}, h("span", {}, caption), h("span", { class: "dl" }, png, svgBtn)));
  f.append(svg);
  if (legend) f.append(legend);
  return f;
}
function legendOf(items) {
  const d = h("div", { class: "legend" });
  for (const [label, color, dash] of items) {
    const i = h("i", { style: `background:${dash ? `repeating-linear-gradient(90deg, ${color} 0 4px, transparent 4px 7px)` : color}` });
    d.append(h("span", {}, i, label));
  }
  return d;
}

/** Render the figures of a run into ``box``; returns the series drawn (tests read it). */
export function renderRunPlots(box, series, app) {
  box.textContent = "";
  const base = `vertip-${series.runId || "run"}-${series.name}`;
  const trials = series.trials.filter((s) => s.t.length > 1);
  box.dataset.runId = series.runId || "";
  box.dataset.trials = String(trials.length);
  box.dataset.samples = String(trials.reduce((n, s) => n + s.t.length, 0));
  if (!trials.length) {
    box.append(h("p", { class: "muted" }, `No tracked samples in ${series.runId || "this recording"} to plot` +
      (series.end && series.end.status ? ` (it ended: ${series.end.status}${series.end.reason ? `, ${series.end.reason}` : ""}).` : ".")));
    return series;
  }
  const col = (i) => TRIAL_COLOURS[i % TRIAL_COLOURS.length];
  const tLabel = (s) => `trial ${s.trial}`;
  const items = trials.map((s, i) => [tLabel(s), col(i)]);
  const desc = `${series.name} (${series.runId}${series.loop ? `, ${series.loop} loop` : ""}, ${trials.length} trial${trials.length > 1 ? "s" : ""})`;
  const path = [];
  const refLabel = series.kind === "suction" ? "planned path" : "reference";
  if (series.reference) path.push({ pts: series.reference, color: REF_COLOUR, dash: "5 3", width: 1.6, label: "reference" });
  trials.forEach((s, i) => path.push({ pts: s.tip, color: col(i), width: 1.4, label: tLabel(s) }));
  box.append(figure("path", `Tip path, top view — ${desc}`,
    svgPlot({ lines: path, xlabel: "x (mm)", ylabel: "y (mm)", equal: true, height: 280, title: `Measured tip path over the reference, ${desc}` }),
    legendOf([...(series.reference ? [[refLabel, REF_COLOUR, true]] : []), ...items]), `${base}-path`, app));
  const over = (key) => trials.map((s, i) => ({ pts: s.t.map((t, j) => [t, s[key][j]]), color: col(i), label: tLabel(s) }));
  const xl = series.kind === "suction" ? "time since start (s)" : "run time (s)";
  if (series.kind === "suction" && trials.some((s) => s.removed.some((v) => v != null))) {
    box.append(figure("removed", `Blood removed — ${desc}`,
      svgPlot({ lines: trials.map((s, i) => ({ pts: s.t.map((t, j) => [t, s.removed[j] == null ? NaN : 100 * s.removed[j]]), color: col(i), label: tLabel(s) })),
        xlabel: xl, ylabel: "removed (%)", yFrom0: true, height: 180, title: `Fraction of the blood removed over time, ${desc}` }), null, `${base}-removed`, app));
  }
  box.append(figure("error", `Tip position error — ${desc}`,
    svgPlot({ lines: over("err"), xlabel: xl, ylabel: "error (mm)", yFrom0: true, height: 180, title: `Tip position error over time, ${desc}` }),
    trials.length > 1 ? legendOf(items) : null, `${base}-error`, app));
  box.append(figure("theta", `Tip angle Θ from vertical — ${desc}`,
    svgPlot({ lines: over("theta"), xlabel: xl, ylabel: "Θ (°)", yFrom0: true, height: 180, title: `Tip angle over time, ${desc}` }),
    trials.length > 1 ? legendOf(items) : null, `${base}-theta`, app));
  return series;
}

/** Fetch a recording (retrying briefly until its writer has written the end line) and parse it. */
export async function loadRecording(app, recId, { waitEndMs = 5000 } = {}) {
  const t0 = performance.now();
  for (;;) {
    const blob = await app.api.blob(`/api/recordings/${encodeURIComponent(recId)}`);
    const rec = parseRecording(await blob.text());
    if (rec.end || performance.now() - t0 > waitEndMs) return rec;
    await new Promise((r) => setTimeout(r, 300));
  }
}

export function initRunPlots(app) {
  const show = async (boxId, recId, what) => {
    const box = document.getElementById(boxId);
    if (!box || !recId) return;
    box.hidden = false;
    box.dataset.loading = recId;
    try {
      const series = runSeries(await loadRecording(app, recId));
      if (box.dataset.loading !== recId) return; // a newer one was asked for
      renderRunPlots(box, series, app);
      app.runPlots = app.runPlots || {};
      app.runPlots[boxId] = series;
    } catch (e) {
      box.textContent = "";
      box.append(h("p", { class: "why" }, `${what}: could not load recording ${recId} (${e.text || e.message}). ` +
        "It is still on the server: try Report in the Recordings tab."));
    } finally {
      if (box.dataset.loading === recId) delete box.dataset.loading;
    }
  };
  app.on("run-done", (info) => show("traj-plots", info.recording_id, "Run plots"));
  app.on("report-shown", (rec) => show("rec-plots", rec.id, "Recording plots"));
  app.on("suction-done", (info) => show("suction-plots", info.recording_id, "Suction plots"));
  app.showRunPlots = show;
}

