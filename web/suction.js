// Suction panel: image in (upload / drop / sim capture), image-to-surface calibration,
// region pick (seed click or polygon), grid resolution, planned path preview and stats,
// start / pause / resume.
import { EndoscopeView } from "./endoscope.js";
import { fmtNum, fmtDuration, fmtVec, h, saveBlob } from "./util.js";
import { checkImageFile, operatorText } from "./messages.js";

// The server's defaults (ServerConfig.max_image_bytes, core.suction.image.decode_image max_pixels):
// the page refuses bigger files up front in plain words; the server checks again.
const MAX_IMAGE_BYTES = 25_000_000;
const MAX_IMAGE_PIXELS = 40_000_000;
const NOT_CALIBRATED = "calibrate this image first: choose \"calibrate\", jog the tip onto 4 or more well-spread " +
  "spots and click where it stands each time, or load a saved calibration";

export function initSuction(app) {
  const $ = (id) => document.getElementById(id);
  const S = { imageId: null, size: null, calibrated: false, planId: null, plan: null, selection: null, planSeq: 0 };
  app.suction = S;

  const view = new EndoscopeView($("endo"), {
    onSeed: (p) => { S.selection = { seed_px: p }; plan(); },
    onPolygon: (poly) => { S.selection = { polygon_px: poly }; plan(); },
    onCalibPoint: (p) => addCalibPoint(p),
  });
  app.endoscope = view;

  // ---- image in ------------------------------------------------------------------------
  async function upload(file) {
    if (!file) return;
    let local = null;
    try { local = await createImageBitmap(file); } catch { /* the server decodes it (or says why not) */ }
    const refusal = checkImageFile(file, { maxBytes: MAX_IMAGE_BYTES, maxPixels: MAX_IMAGE_PIXELS,
      width: local ? local.width : NaN, height: local ? local.height : NaN });
    if (refusal) { failedImage(file.name, refusal); return; }
    const form = new FormData();
    form.append("file", file, file.name);
    $("img-info").textContent = `uploading ${file.name} …`;
    delete $("img-info").dataset.failed;
    let r = null, err = null;
    try { r = await app.api.request("POST", "/api/suction/image", { form, timeoutMs: 60000 }); } catch (e) { err = e; }
    if (!r) { app.error(err, "Upload image"); failedImage(file.name, operatorText(err.text || String(err), err)); return; }
    let bmp = local;
    if (!bmp) bmp = await fetchImage(r.image_id, false);
    setImage(r, bmp, `${file.name}`);
    app.log("info", `image ${r.image_id} uploaded (${r.width}×${r.height})`, { kind: "suction" });
  }

  /** A failed upload/capture leaves no old image or plan behind and says what happened. */
  function failedImage(name, why) {
    S.imageId = null; S.size = null; S.calibrated = false; S.planId = null; S.plan = null; S.selection = null;
    S.homography = null; S.homographyInv = null;
    view.tipPx = null;
    view.clear();
    $("endo").dataset.imageId = "";
    const info = $("img-info");
    info.dataset.failed = "true";
    info.classList.add("img-state");
    info.textContent = `${name} was not loaded: ${why}${/[.!?]$/.test(why) ? "" : "."} No image is loaded now.`;
    $("calib-status").textContent = "not calibrated — no image";
    renderCalib(); renderPlan(); gates();
  }

  async function capture() {
    $("img-info").textContent = "capturing …";
    delete $("img-info").dataset.failed;
    let r = null;
    try { r = await app.api.post("/api/suction/capture", {}, { timeoutMs: 20000 }); } catch (e) {
      app.error(e, "Capture endoscope");
      failedImage("the endoscope frame", operatorText(e.text || String(e), e));
      return;
    }
    const bmp = await fetchImage(r.image_id, false);
    if (!bmp) return;
    setImage(r, bmp, "simulated endoscope");
    app.log("info", `endoscope frame ${r.image_id} captured (${r.width}×${r.height})`, { kind: "suction" });
  }

  async function fetchImage(id, overlay) {
    try {
      const blob = await app.api.blob(`/api/suction/image/${encodeURIComponent(id)}${overlay ? "?overlay=1" : ""}`);
      return await createImageBitmap(blob);
    } catch (e) {
      app.error(e, overlay ? "Load segmentation overlay" : "Load image");
      return null;
    }
  }

  function setImage(r, bmp, label) {
    S.imageId = r.image_id;
    S.size = [r.width, r.height];
    S.calibrated = !!r.calibrated;
    S.planId = null; S.plan = null; S.selection = null; S.homographyInv = null;
    S.homography = Array.isArray(r.homography) ? r.homography : null; // image -> surface, when the server sends it
    view.tipPx = null;
    view.setImage(bmp, S.size);
    $("endo").dataset.imageId = r.image_id;
    delete $("img-info").dataset.failed;
    $("img-info").textContent = `${label} · ${r.width}×${r.height} px · id ${r.image_id}`;
    $("suction-result").hidden = true;
    $("calib-status").textContent = S.calibrated ? "calibrated by the simulator (known camera pose)" : "not calibrated — calibrate or load a calibration";
    renderCalib();
    renderPlan();
    gates();
  }

  $("img-file").addEventListener("change", (e) => { upload(e.target.files[0]); e.target.value = ""; });
  $("btn-capture").addEventListener("click", capture);
  const drop = $("drop");
  drop.addEventListener("dragover", (e) => { e.preventDefault(); drop.classList.add("over"); });
  drop.addEventListener("dragleave", () => drop.classList.remove("over"));
  drop.addEventListener("drop", (e) => {
    e.preventDefault(); drop.classList.remove("over");
    const f = e.dataTransfer && e.dataTransfer.files[0];
    const r = app.why("image");
    if (r) { app.banner(`Cannot load an image: ${r}`, "warning"); return; }
    if (f) upload(f);
  });

  // ---- click mode ----------------------------------------------------------------------
  for (const r of document.querySelectorAll('input[name="endo-mode"]')) {
    r.addEventListener("change", () => {
      if (!r.checked) return;
      view.setMode(r.value);
      $("poly-tools").hidden = r.value !== "polygon";
      $("calib-tools").hidden = r.value !== "calibrate";
    });
  }
  $("btn-poly-close").addEventListener("click", () => view.closePolygon());
  $("btn-poly-clear").addEventListener("click", () => view.clearPolygon());
  $("show-overlay").addEventListener("change", (e) => { view.showOverlay = e.target.checked; view.redraw(); });

  // ---- calibration ---------------------------------------------------------------------
  function addCalibPoint(p) {
    const tip = app.tick && app.tick.tip_mm;
    if (!tip) { app.banner("No live tip position yet: calibration needs telemetry (is the console connected?)", "warning"); return; }
    view.calib.push({ px: p, rcm: tip.slice() });
    renderCalib();
    view.redraw();
  }
  function renderCalib() {
    const ol = $("calib-list");
    ol.textContent = "";
    view.calib.forEach((cp, i) => {
      ol.append(h("li", {}, `pixel (${fmtNum(cp.px[0], 0)}, ${fmtNum(cp.px[1], 0)}) ↔ tip (${fmtVec(cp.rcm)}) mm `,
        h("button", { class: "btn small subtle", type: "button", "aria-label": `remove point ${i + 1}`,
          onclick: () => { view.calib.splice(i, 1); renderCalib(); view.redraw(); } }, "×")));
    });
    const n = view.calib.length;
    const btn = $("btn-calib-solve");
    const lease = app.why("image");
    btn.disabled = !!lease || n < 4 || !S.imageId;
    btn.title = lease ? `Compute calibration: ${lease}` : !S.imageId ? "load or capture an image first" : n < 4 ? `needs at least 4 points (have ${n})` : "";
    $("btn-calib-undo").disabled = !n;
  }
  async function solveCalibration(pixels, rcm) {
    const r = await app.call("Calibration", () => app.api.post("/api/suction/calibration",
      { image_id: S.imageId, pixels, rcm_mm: rcm }));
    if (!r) return;
    S.calibrated = true;
    S.homography = r.homography;
    S.homographyInv = null;
    const e = r.reprojection_error_px;
    $("calib-status").textContent = `calibrated from ${pixels.length} points · reprojection error ${fmtNum(e, 2)} px` +
      (Number.isFinite(r.reprojection_max_px) ? ` (max ${fmtNum(r.reprojection_max_px, 2)} px)` : "") +
      (Number.isFinite(r.transfer_error_mm) ? ` · ${fmtNum(r.transfer_error_mm, 2)} mm on the surface` : "");
    app.log(e > 5 ? "warning" : "info", `calibration: reprojection error ${fmtNum(e, 2)} px (${pixels.length} points)`, { kind: "calibration" });
    if (S.selection) plan();
  }
  $("btn-calib-solve").addEventListener("click", () =>
    solveCalibration(view.calib.map((c) => c.px), view.calib.map((c) => c.rcm)));
  $("btn-calib-undo").addEventListener("click", () => { view.calib.pop(); renderCalib(); view.redraw(); });
  $("btn-calib-save").addEventListener("click", () => {
    const data = { kind: "vertip-image-calibration", image_size: S.size, pixels: view.calib.map((c) => c.px),
      rcm_mm: view.calib.map((c) => c.rcm), saved: new Date().toISOString() };
    saveBlob(new Blob([JSON.stringify(data, null, 2)], { type: "application/json" }), "vertip-calibration.json");
  });
  $("calib-file").addEventListener("change", async (e) => {
    const f = e.target.files[0];
    e.target.value = "";
    if (!f) return;
    if (!S.imageId) { app.banner("Load or capture an image before loading a calibration.", "warning"); return; }
    let data;
    try { data = JSON.parse(await f.text()); } catch (err) { app.banner(`${f.name} is not JSON: ${err.message}`, "warning"); return; }
    if (!Array.isArray(data.pixels) || !Array.isArray(data.rcm_mm)) {
      app.banner(`${f.name} has no "pixels" and "rcm_mm" lists (save one with "Save points…").`, "warning");
      return;
    }
    view.calib = data.pixels.map((px, i) => ({ px, rcm: data.rcm_mm[i] }));
    renderCalib(); view.redraw();
    solveCalibration(data.pixels, data.rcm_mm);
  });

  // ---- planning ------------------------------------------------------------------------
  const grid = $("grid-u");
  const gridVal = () => Number(grid.value);
  grid.addEventListener("input", () => { $("grid-val").textContent = `${gridVal()} × ${gridVal()}`; });
  let gridTimer = 0;
  grid.addEventListener("change", () => { clearTimeout(gridTimer); gridTimer = setTimeout(() => { if (S.selection) plan(); }, 150); });

  async function plan() {
    if (!S.imageId || !S.selection) return;
    const seq = ++S.planSeq; // only the newest answer is shown
    const body = { image_id: S.imageId, ...S.selection, grid: [gridVal(), gridVal()] };
    $("plan-stats").dataset.busy = "1";
    try {
      const r = await app.api.post("/api/suction/plan", body, { timeoutMs: 60000 });
      if (seq !== S.planSeq) return;
      S.planId = r.plan_id; S.plan = r;
      view.setPath(r.path_px || null);
      const ov = await fetchImage(S.imageId, true);
      if (seq === S.planSeq && ov) view.setOverlay(ov);
      app.log("info", Number.isFinite(r.area_mm2) ? `suction plan ${r.plan_id}: ${fmtNum(r.area_mm2, 0)} mm², path ${fmtNum(r.path_length_mm, 0)} mm, ~${fmtDuration(r.est_time_s)}` :
        `suction plan ${r.plan_id}: pixel preview only (the image is not calibrated, so no mm or time)`, { kind: "suction" });
      for (const w of r.warnings || []) app.log("warning", operatorText(w), { kind: "suction plan" });
    } catch (e) {
      if (seq !== S.planSeq) return;
      S.planId = null; S.plan = null;
      view.setPath(null);
      app.error(e, "Plan suction");
    } finally {
      if (seq === S.planSeq) delete $("plan-stats").dataset.busy;
      renderPlan();
      gates();
    }
  }

  function renderPlan() {
    const p = S.plan;
    const pct = (v) => (Number.isFinite(v) ? `${(v * 100).toFixed(0)} %` : "—");
    $("st-area").textContent = p ? `${fmtNum(p.area_mm2, 0)} mm²` : "—";
    $("st-reach").textContent = p ? pct(p.reachable_fraction) : "—";
    $("st-cov").textContent = p ? pct(p.coverage) : "—";
    $("st-len").textContent = p ? `${fmtNum(p.path_length_mm, 0)} mm` : "—";
    $("st-time").textContent = p ? fmtDuration(p.est_time_s) : "—";
    const ul = $("plan-warnings");
    ul.textContent = "";
    for (const w of (p && p.warnings) || []) ul.append(h("li", {}, operatorText(w)));
    $("endo").dataset.planId = p ? p.plan_id : "";
  }

  // ---- run -----------------------------------------------------------------------------
  // "live" (the default): the server's drain strategy decides on the live measurement, no plan;
  // "path": the plan above
  const strategy = () => $("suction-strategy").value || "live";
  const CONTINUOUS = {
    live: ["keep watching",
      "once the field is measured clear, keep watching and drain new bleeding until the time limit; abort or pause ends it"],
    path: ["continuous",
      "when a run ends with blood left or outside its plan, re-plan on the live view and go on until the field is clear; abort or pause ends it"],
  };
  function showStrategy() {
    const st = strategy();
    $("live-opts").hidden = st !== "live";
    $("suction-continuous-text").textContent = CONTINUOUS[st][0];
    $("suction-continuous-label").title = CONTINUOUS[st][1];  // (short on the bar: it holds the main action)
    gates();
  }
  $("suction-strategy").addEventListener("change", showStrategy);

  $("btn-suction-start").addEventListener("click", async () => {
    const st = strategy();
    const body = { strategy: st, flow_ml_min: Number($("flow").value), origin: "browser",
      continuous: $("suction-continuous").checked };
    if (st === "path") body.plan_id = S.planId;
    else body.t_max_s = Number($("live-tmax").value);
    // the field before a live run is the live view's frame (a path run's is the planned image)
    const before = st === "live" ? await liveFrame() : view.image;
    const r = await app.call("Start suction", () => app.api.post("/api/suction/start", body, { timeoutMs: 20000 }));
    // (the server logs the run start itself)
    if (r) {
      S.runId = r.run_id; S.runRecording = r.recording_id || null; S.runImage = before; S.runSeen = false;
      S.runStrategy = st; S.runRemoved = null;
    }
  });
  async function liveFrame() {
    try { return await createImageBitmap(await app.api.blob("/api/endoscope/frame.jpg")); } catch { return null; }
  }
  // the live view's status poll (live_endoscope.js): a live run's progress is the blood measured removed
  document.addEventListener("vertip:endoscope-status", (e) => {
    const m = e.detail && e.detail.measurement;
    S.runRemoved = m && Number.isFinite(m.remaining_fraction) ? Math.max(0, 1 - m.remaining_fraction) : null;
  });
  const pause = () => app.command("/api/pause", "Pause");
  const resume = () => app.command("/api/resume", "Resume");
  $("btn-pause").addEventListener("click", pause);
  $("btn-resume").addEventListener("click", resume);
  $("btn-pause-2").addEventListener("click", pause);
  $("btn-resume-2").addEventListener("click", resume);

  function gates() {
    const img = app.why("image");
    app.gate($("btn-capture"), "image");
    const fileLabel = $("img-file").parentElement;
    $("img-file").disabled = !!img;
    fileLabel.classList.toggle("disabled", !!img);
    fileLabel.title = img ? `Choose image: ${img}` : "";
    $("calib-file").disabled = !!img;
    const noPlan = strategy() === "live" ? null : !S.imageId ? "load or capture an image, then pick a region" :
      !S.calibrated ? NOT_CALIBRATED : !S.planId ? "pick a region to plan a path first (or choose live drain)" : null;
    const r = app.gate($("btn-suction-start"), "run", app.why("run") || noPlan);
    app.gate($("btn-pause"), "pause"); app.gate($("btn-resume"), "resume");
    app.gate($("btn-pause-2"), "pause"); app.gate($("btn-resume-2"), "resume");
    $("suction-why").textContent = r ? `Start suction: ${r}` : "";
  }
  app.on("gates", () => { gates(); renderCalib(); });
  showStrategy();
  renderCalib();

  app.on("tick", (m) => {
    // live tip on the image, through the inverse of the image->surface homography
    if (S.homography && m.tip_mm && S.imageId) {
      const p = project(S.homographyInv ||= invert3(S.homography), m.tip_mm[0], m.tip_mm[1]);
      view.tipPx = p;
      view.redraw();
    }
    const run = m.run;
    const bar = $("suction-progress");
    const mine = run && (run.kind === "suction" || (S.runId && run.run_id === S.runId));
    bar.hidden = !mine;
    const live = mine && S.runStrategy === "live" && run.run_id === S.runId;
    if (mine) bar.value = live ? S.runRemoved || 0 : run.progress || 0;  // live: no path to be along
    bar.title = live ? "blood removed (measured on the live view)" : "progress along the planned path";
    if (mine && S.runId && run.run_id === S.runId) S.runSeen = true;
    else if (S.runId && S.runSeen && !mine) suctionEnded(S.runId);
  });

  /** After a suction run: the field before and after, and the figures of its recording. */
  async function suctionEnded(runId) {
    S.runId = null; S.runSeen = false;
    let info = null;
    try { info = await app.api.get(`/api/runs/${encodeURIComponent(runId)}`); } catch { /* plots need its recording id */ }
    const recId = (info && info.recording_id) || S.runRecording;
    $("suction-result").hidden = false;
    $("suction-result-name").textContent = `${runId}${info ? ` · ${info.state}` : ""}` +
      (info && info.suction && Number.isFinite(info.suction.fraction_removed) ? ` · ${(100 * info.suction.fraction_removed).toFixed(0)} % removed` : "");
    drawField($("field-before"), S.runImage);
    drawField($("field-after"), null, "capturing …");
    if (recId) app.emit("suction-done", { run_id: runId, recording_id: recId });
    if (app.why("image")) { drawField($("field-after"), null, `no image after: ${app.why("image")}`); return; }
    try {
      const r = await app.api.post("/api/suction/capture", {}, { timeoutMs: 20000 });
      const blob = await app.api.blob(`/api/suction/image/${encodeURIComponent(r.image_id)}`);
      drawField($("field-after"), await createImageBitmap(blob));
      $("field-after").dataset.imageId = r.image_id;
    } catch (e) {
      drawField($("field-after"), null, `no image after the run: ${e.text || e.message}`);
    }
  }
}

function invert3(m) {
  const [[a, b, c], [d, e, f], [g, h, i]] = m;
  const A = e * i - f * h, B = -(d * i - f * g), C = d * h - e * g;
  const det = a * A + b * B + c * C;
  if (!Number.isFinite(det) || Math.abs(det) < 1e-12) return null;
  return [[A / det, -(b * i - c * h) / det, (b * f - c * e) / det],
    [B / det, (a * i - c * g) / det, -(a * f - c * d) / det],
    [C / det, -(a * h - b * g) / det, (a * e - b * d) / det]];
}
function project(m, x, y) {
  if (!m) return null;
  const w = m[2][0] * x + m[2][1] * y + m[2][2];
  if (!Number.isFinite(w) || Math.abs(w) < 1e-12) return null;
  return [(m[0][0] * x + m[0][1] * y + m[0][2]) / w, (m[1][0] * x + m[1][1] * y + m[1][2]) / w];
}

function drawField(canvas, bmp, text = "") {
  const dpr = window.devicePixelRatio || 1, w = canvas.clientWidth || 200, hh = canvas.clientHeight || 150;
  canvas.width = Math.round(w * dpr); canvas.height = Math.round(hh * dpr);
  const g = canvas.getContext("2d");
  g.setTransform(dpr, 0, 0, dpr, 0, 0);
  g.fillStyle = "#1d2530"; g.fillRect(0, 0, w, hh);
  if (bmp) {
    const s = Math.min(w / bmp.width, hh / bmp.height);
    g.drawImage(bmp, (w - bmp.width * s) / 2, (hh - bmp.height * s) / 2, bmp.width * s, bmp.height * s);
    canvas.dataset.drawn = "1";
  } else {
    g.fillStyle = "#c9d3de"; g.font = "12px system-ui, sans-serif"; g.textAlign = "center";
    g.fillText(text, w / 2, hh / 2);
    delete canvas.dataset.drawn;
  }
}
