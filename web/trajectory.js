// Trajectory panel: choose a paper trajectory or a CSV, duration/trials/loop, preview the
// path (top view with the reachable annulus), run it, and show the RMSE in Table I layout.
import { fmtNum, h } from "./util.js";

const LETTERS = "abcdefghijklmnopqrstuvwxyz";

export function initTrajectory(app) {
  const $ = (id) => document.getElementById(id);
  const T = { info: null, custom: null, preview: null, trace: [], runId: null, rows: 0, polling: false };
  app.trajectory = T;
  const sel = $("traj-name");

  async function loadList() {
    const r = await app.call("List trajectories", () => app.api.get("/api/trajectories"));
    if (!r) return;
    T.info = r;
    sel.textContent = "";
    for (const n of r.names || []) sel.append(h("option", { value: n }, n));
    sel.append(h("option", { value: "custom" }, "custom (CSV)"));
    setDefaultDuration();
    draw();
  }
  function setDefaultDuration() {
    const d = T.info && T.info.default_durations_s && T.info.default_durations_s[sel.value];
    if (d) $("traj-duration").value = d;
  }
  // A preview describes one request: any change of trajectory or duration drops it (and its caption).
  const dropPreview = () => { T.preview = null; $("traj-report").textContent = ""; draw(); gates(); };
  sel.addEventListener("change", () => { setDefaultDuration(); dropPreview(); });
  $("traj-duration").addEventListener("change", dropPreview);

  $("traj-csv").addEventListener("change", async (e) => {
    const f = e.target.files[0];
    if (!f) return;
    try {
      T.custom = parseCsv(await f.text(), T.info ? T.info.work_plane_z_mm : null);
      sel.value = "custom";
      T.preview = null;
      app.log("info", `CSV ${f.name}: ${T.custom.length} points`, { kind: "trajectory" });
    } catch (err) {
      T.custom = null;
      app.banner(`${f.name}: ${err.message}`, "warning");
    }
    draw(); gates();
  });

  function request() {
    const body = { name: sel.value, duration_s: Number($("traj-duration").value) || undefined };
    if (sel.value === "custom") body.points_mm = T.custom || [];
    return body;
  }

  $("btn-traj-preview").addEventListener("click", async () => {
    const r = await app.call("Preview trajectory", () => app.api.post("/api/trajectories/preview", request()));
    if (!r) return;
    T.preview = r;
    T.trace = [];
    const rep = r.report || {};
    $("traj-report").textContent = `${r.name}: ${r.n_points ?? (r.points_mm || []).length} points over ${fmtNum(r.duration_s, 1)} s · ` +
      (r.reachable ? "all points reachable" : `NOT fully reachable${rep.max_projection_mm != null ? ` (max projection ${fmtNum(rep.max_projection_mm, 1)} mm)` : ""}`) +
      (Object.keys(rep).length ? ` · ${summarise(rep)}` : "");
    $("traj-report").dataset.reachable = String(!!r.reachable);
    draw();
  });

  $("btn-traj-run").addEventListener("click", async () => {
    const body = { ...request(), trials: Number($("traj-trials").value) || 1,
      loop: document.querySelector('input[name="traj-loop"]:checked').value, origin: "browser" };
    const r = await app.call("Run trajectory", () => app.api.post("/api/runs", body));
    if (!r) return;
    T.runId = r.run_id;
    T.trace = [];
    T.runName = body.name;
    // (the server logs "run … started" itself; the page does not log it a second time)
    if (!T.preview || T.preview.name !== body.name) $("traj-report").textContent = `running ${body.name}; press Preview to see its path report`;
    poll();
  });

  async function poll() {
    if (T.polling) return;
    T.polling = true;
    try {
      while (T.runId) {
        let info;
        try { info = await app.api.get(`/api/runs/${encodeURIComponent(T.runId)}`); }
        catch (e) { if (e.status === 404) { app.error(e, "Run"); T.runId = null; break; } await sleep(1000); continue; }
        showProgress(info);
        if (["done", "aborted", "fault"].includes(info.state)) {
          T.runId = null;
          if (info.state === "done" && info.result) addRow(info);
          else {
            app.log(info.state === "fault" ? "error" : "warning", `run ${info.run_id} ${info.state}`, { kind: "run" });
            app.emit("run-done", info); // plots of what was recorded up to the end
          }
          break;
        }
        await sleep(400);
      }
    } finally { T.polling = false; }
  }

  function showProgress(info) {
    const bar = $("traj-progress");
    bar.hidden = false;
    bar.value = info.progress || 0;
    $("traj-progress-text").textContent = `${info.name} · trial ${info.trial}/${info.trials} · ${(100 * (info.progress || 0)).toFixed(0)} % · ${info.state}`;
  }

  function addRow(info) {
    const t = info.result.table || {};
    const tb = $("rmse-table").tBodies[0];
    const n = info.result.n_trials || info.trials;
    const label = `(${LETTERS[T.rows % 26]}) ${info.name} · N = ${n} · ${info.loop || ""} loop`;
    T.rows++;
    const tr = h("tr", { "data-run-id": info.run_id },
      h("th", { scope: "row" }, label),
      ...["x_mm", "y_mm", "z_mm", "norm_mm", "theta_deg"].map((k) => h("td", {}, fmtNum(t[k], 4))));
    tb.prepend(tr);
    tr.title = `${info.run_id}: ${n} trial(s), ${info.loop} loop${info.result.n_samples ? `, ${info.result.n_samples} samples per trial` : ""}, recording ${info.recording_id}`;
    $("rmse-caption").textContent = "RMSE of the measured tip trajectories, one row per run (newest first; trials N and loop in each row)";
    $("rmse").hidden = false;
    app.log("info", `run ${info.run_id} done: ‖p‖ RMSE ${fmtNum(t.norm_mm, 2)} mm, Θ ${fmtNum(t.theta_deg, 2)}°`, { kind: "run" });
    app.emit("run-done", info);
  }

  // ---- drawing: top view, x right, y up ------------------------------------------------
  const canvas = $("traj-canvas");
  function draw() {
    const dpr = window.devicePixelRatio || 1;
    const w = canvas.clientWidth, hh = canvas.clientHeight;
    if (!w || !hh) return;
    canvas.width = Math.round(w * dpr); canvas.height = Math.round(hh * dpr);
    const g = canvas.getContext("2d");
    g.setTransform(dpr, 0, 0, dpr, 0, 0);
    g.clearRect(0, 0, w, hh);
    const reach = T.info && T.info.reach;
    const pts = T.preview ? T.preview.points_mm : (sel.value === "custom" ? T.custom : null);
    let R = reach && reach.rho_max_mm ? reach.rho_max_mm * 1.1 : 40;
    for (const p of pts || []) R = Math.max(R, Math.hypot(p[0], p[1]) * 1.1);
    const s = Math.min(w, hh) / (2 * R);
    const X = (x) => w / 2 + x * s, Y = (y) => hh / 2 - y * s;
    if (reach && reach.rho_max_mm) {
      g.fillStyle = "rgba(30,125,70,0.08)";
      g.beginPath(); g.arc(X(0), Y(0), reach.rho_max_mm * s, 0, 2 * Math.PI);
      if (reach.rho_min_mm > 0) g.arc(X(0), Y(0), reach.rho_min_mm * s, 0, 2 * Math.PI, true);
      g.fill("evenodd");
      g.strokeStyle = "rgba(30,125,70,0.45)"; g.setLineDash([4, 3]); g.stroke(); g.setLineDash([]);
    }
    g.strokeStyle = "#d5dde5"; g.lineWidth = 1;
    g.beginPath(); g.moveTo(0, Y(0)); g.lineTo(w, Y(0)); g.moveTo(X(0), 0); g.lineTo(X(0), hh); g.stroke();
    g.fillStyle = "#5f6f7f"; g.font = "11px system-ui, sans-serif";
    g.fillText("x", w - 10, Y(0) - 4); g.fillText("y", X(0) + 4, 10);
    g.fillText(`top view · reach ${reach ? `${fmtNum(reach.rho_min_mm, 0)}–${fmtNum(reach.rho_max_mm, 0)} mm` : "—"}`, 6, hh - 6);
    if (pts && pts.length) {
      g.strokeStyle = "#2f6fb0"; g.lineWidth = 1.8;
      g.beginPath(); pts.forEach((p, i) => (i ? g.lineTo(X(p[0]), Y(p[1])) : g.moveTo(X(p[0]), Y(p[1])))); g.stroke();
      g.fillStyle = "#2f6fb0"; g.beginPath(); g.arc(X(pts[0][0]), Y(pts[0][1]), 4, 0, 2 * Math.PI); g.fill();
    }
    if (T.trace.length > 1) {
      g.strokeStyle = "#0b7a75"; g.lineWidth = 1.4;
      g.beginPath(); T.trace.forEach((p, i) => (i ? g.lineTo(X(p[0]), Y(p[1])) : g.moveTo(X(p[0]), Y(p[1])))); g.stroke();
    }
    const tip = app.tick && app.tick.tip_mm;
    if (tip) { g.fillStyle = "#ef476f"; g.beginPath(); g.arc(X(tip[0]), Y(tip[1]), 3.5, 0, 2 * Math.PI); g.fill(); }
  }
  let drawPending = false;
  app.on("tick", (m) => {
    if (m.run && m.tip_mm && m.state === "RUNNING") {
      T.trace.push(m.tip_mm);
      if (T.trace.length > 20000) T.trace.splice(0, 10000);
    }
    if (document.getElementById("pane-trajectory").hidden || drawPending) return;
    drawPending = true;
    requestAnimationFrame(() => { drawPending = false; draw(); });
  });
  document.addEventListener("tab-shown", () => requestAnimationFrame(draw));

  function gates() {
    const custom = sel.value === "custom" && !(T.custom && T.custom.length >= 2) ? "choose a CSV file with at least 2 points" : null;
    const r = app.gate($("btn-traj-run"), "run", app.why("run") || custom);
    app.gate($("btn-traj-preview"), "plan", custom);
    $("traj-why").textContent = r ? `Run: ${r}` : "";
  }
  app.on("gates", gates);
  gates();
  loadList();
}

/** CSV of x,y[,z] in mm (header optional; ',', ';', tab or space separated). */
export function parseCsv(text, zDefault) {
  const pts = [];
  for (const line of text.split(/\r?\n/)) {
    const cells = line.trim().split(/[,;\t ]+/).filter(Boolean);
    if (!cells.length || line.trim().startsWith("#")) continue;
    const nums = cells.map(Number);
    if (nums.some((v) => !Number.isFinite(v))) {
      if (!pts.length) continue; // header line
      throw new Error(`line "${line.trim()}" is not numbers`);
    }
    if (nums.length < 2) throw new Error(`line "${line.trim()}" needs x,y or x,y,z`);
    const z = nums.length >= 3 ? nums[2] : zDefault;
    if (!Number.isFinite(z)) throw new Error("2-column CSV needs the work-plane z from the server");
    pts.push([nums[0], nums[1], z]);
  }
  if (pts.length < 2) throw new Error("needs at least 2 points (x,y[,z] in mm per line)");
  if (pts.length > 5000) throw new Error(`has ${pts.length} points; at most 5000`);
  return pts;
}

function summarise(rep) {
  return Object.entries(rep).filter(([, v]) => typeof v === "number" || typeof v === "boolean")
    .filter(([k]) => !/^n_points$/.test(k)).slice(0, 4)
    .map(([k, v]) => `${k.replace(/_/g, " ")} ${typeof v === "number" ? (Number.isInteger(v) ? v : fmtNum(v, 2)) : v}`).join(", ");
}
const sleep = (ms) => new Promise((r) => setTimeout(r, ms));
