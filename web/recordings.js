// Recordings panel: list, download, recomputed report (Table I layout) and replay with
// play/pause/seek/speed. The replay drives the 3-D scene and the charts through the
// server's telemetry stream (ticks flagged "replay").
import { fmtBytes, fmtNum, h, saveBlob } from "./util.js";

export function initRecordings(app) {
  const $ = (id) => document.getElementById(id);
  const R = { list: [], replay: null, seeking: false, timer: 0 };
  app.recordings = R;

  async function refresh() {
    const r = await app.call("List recordings", () => app.api.get("/api/recordings"));
    if (!r) return;
    R.list = r.recordings || [];
    const tb = $("rec-body");
    tb.textContent = "";
    for (const rec of R.list) {
      const tr = h("tr", { "data-id": rec.id },
        h("td", { class: "mono" }, rec.name || rec.id),
        h("td", {}, fmtBytes(rec.size_bytes)),
        h("td", {}, fmtTime(rec.modified_utc ?? rec.modified)),
        h("td", { class: "act" },
          h("button", { class: "btn small", type: "button", "data-act": "report", onclick: () => report(rec) }, "Report"),
          " ",
          h("button", { class: "btn small", type: "button", "data-act": "replay", onclick: () => startReplay(rec) }, "Replay"),
          " ",
          h("button", { class: "btn small subtle", type: "button", "data-act": "download", onclick: () => download(rec) }, "Download")));
      tb.append(tr);
    }
    $("rec-count").textContent = `${R.list.length} recording${R.list.length === 1 ? "" : "s"}`;
    gates();
  }

  async function download(rec) {
    try {
      const blob = await app.api.blob(`/api/recordings/${encodeURIComponent(rec.id)}`);
      saveBlob(blob, rec.id);
    } catch (e) { app.error(e, "Download recording"); }
  }

  async function report(rec) {
    const r = await app.call("Recording report", () => app.api.get(`/api/recordings/${encodeURIComponent(rec.id)}/report`, { timeoutMs: 60000 }));
    if (!r) return;
    $("report").hidden = false;
    $("report-name").textContent = rec.name || rec.id;
    const run = r.run || {};
    $("report-meta").textContent = [
      run.kind ? `${run.kind} ${run.name || ""}` : null,
      run.loop ? `${run.loop} loop` : null,
      Number.isFinite(r.duration_s) ? `${fmtNum(r.duration_s, 1)} s` : null,
      `${r.n_ticks} ticks, ${r.n_events} events`,
      r.truncated ? "TRUNCATED: the file ends mid-run; read up to the last complete tick" : (r.complete === false ? "incomplete" : null),
    ].filter(Boolean).join(" · ");
    $("report-meta").dataset.truncated = String(!!r.truncated);
    const tb = $("report-table").tBodies[0];
    tb.textContent = "";
    // rows: one per run (list form) or the run of this file with its per-trial rows
    const rows = [];
    for (const x of r.runs || []) rows.push([`${x.name}${x.trials ? ` (N=${x.trials})` : ""}`, x.table || {}]);
    if (r.result && r.result.table) {
      const n = r.result.n_trials || run.trials || 1;
      rows.push([`${run.name || "run"} (N=${n})`, r.result.table]);
      if (n > 1) (r.result.per_trial || []).forEach((t, i) => rows.push([`  trial ${i + 1}`, t]));
    }
    app.emit("report-shown", rec); // figures of this recording (runplots.js)
    if (!rows.length) tb.append(h("tr", {}, h("td", { colspan: "6" }, "no tracked trajectory samples in this recording")));
    for (const [label, t] of rows) {
      tb.append(h("tr", {}, h("th", { scope: "row" }, label),
        ...["x_mm", "y_mm", "z_mm", "norm_mm", "theta_deg"].map((k) => h("td", {}, fmtNum(t[k], 4)))));
    }
  }

  // ---- replay --------------------------------------------------------------------------
  async function startReplay(rec) {
    const speed = Number($("replay-speed").value) || 1;
    const r = await app.call("Start replay", () => app.api.post("/api/replays", { recording_id: rec.id, speed, ...(app.api.streamId ? { stream_id: app.api.streamId } : {}) }));
    if (!r) return;
    R.replay = { id: r.replay_id, rec, duration_s: r.duration_s || 0, paused: false, t_s: 0 };
    app.charts.err.clear(); app.charts.theta.clear();
    $("replay").hidden = false;
    $("replay-name").textContent = rec.name || rec.id;
    $("replay-seek").max = String(R.replay.duration_s || 1);
    for (const tr of $("rec-body").children) tr.dataset.active = String(tr.dataset.id === rec.id);
    app.log("info", `replay ${r.replay_id} of ${rec.id} (${fmtNum(r.duration_s, 1)} s) at ${speed}×`, { kind: "replay" });
    clearInterval(R.timer);
    R.timer = setInterval(pollReplay, 250);
    renderReplay();
  }

  async function control(action, extra = {}) {
    if (!R.replay) return;
    const r = await app.call(`Replay ${action}`, () => app.api.post(`/api/replays/${encodeURIComponent(R.replay.id)}/control`, { action, ...extra }));
    if (r) applyReplay(r);
    return r;
  }

  async function pollReplay() {
    if (!R.replay || R.polling) return;
    R.polling = true;
    try { applyReplay(await app.api.get(`/api/replays/${encodeURIComponent(R.replay.id)}`, { timeoutMs: 2000 })); }
    catch (e) { if (e.status === 404) endReplay("replay ended"); }
    finally { R.polling = false; }
  }

  function applyReplay(r) {
    if (!R.replay || !r) return;
    Object.assign(R.replay, { t_s: r.t_s, duration_s: r.duration_s ?? R.replay.duration_s, paused: !!r.paused, speed: r.speed, done: !!r.done });
    renderReplay();
    if (r.done) endReplay(`replay of ${R.replay.rec.id} finished`);
  }

  function endReplay(msg) {
    clearInterval(R.timer);
    if (R.replay) app.log("info", msg, { kind: "replay" });
    if (R.replay) R.replay.done = true;
    renderReplay();
  }

  function renderReplay() {
    const p = R.replay;
    if (!p) return;
    const seek = $("replay-seek");
    seek.max = String(p.duration_s || 1);
    if (!R.seeking) seek.value = String(p.t_s || 0);
    $("replay-time").textContent = `${fmtNum(p.t_s, 1)} / ${fmtNum(p.duration_s, 1)} s${p.done ? " · done" : ""}`;
    $("btn-replay-play").textContent = p.paused || p.done ? "Play" : "Pause";
    $("replay").dataset.state = p.done ? "done" : p.paused ? "paused" : "playing";
  }

  $("btn-replay-play").addEventListener("click", () => {
    if (!R.replay) return;
    if (R.replay.done) { startReplay(R.replay.rec); return; }
    control(R.replay.paused ? "play" : "pause");
  });
  const seek = $("replay-seek");
  seek.addEventListener("input", () => { R.seeking = true; $("replay-time").textContent = `${Number(seek.value).toFixed(1)} / ${fmtNum(R.replay && R.replay.duration_s, 1)} s`; });
  seek.addEventListener("change", async () => {
    app.charts.err.clear(); app.charts.theta.clear();
    await control("seek", { t_s: Number(seek.value) });
    R.seeking = false;
  });
  $("replay-speed").addEventListener("change", () => control("speed", { speed: Number($("replay-speed").value) }));
  $("btn-replay-stop").addEventListener("click", async () => {
    await control("stop");
    endReplay("replay stopped");
    $("replay").hidden = true;
    R.replay = null;
  });

  function gates() {
    const why = app.why("replay");
    for (const b of document.querySelectorAll('#rec-body [data-act="replay"]')) app.gate(b, "replay", why);
  }
  app.on("gates", gates);
  $("btn-rec-refresh").addEventListener("click", refresh);
  document.addEventListener("tab-shown", (e) => { if (e.target.id === "tab-recordings") refresh(); });
  app.on("state", (s) => { if (s === "READY" && !document.getElementById("pane-recordings").hidden) refresh(); });
}

function fmtTime(v) {
  if (v == null) return "—";
  const d = typeof v === "number" ? new Date(v * (v < 1e12 ? 1000 : 1)) : new Date(v);
  return Number.isNaN(d.getTime()) ? String(v) : d.toLocaleString([], { hour12: false });
}
