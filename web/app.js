// Vertip operator console: boot, shared context, header (state, health, lease), abort,
// event log and live charts. The workflow panels live in their own modules.
import { Api, Telemetry, takeToken, setToken, forgetToken, ApiError } from "./api.js";
import { StripChart } from "./chart.js";
import { initSuction } from "./suction.js";
import { initTrajectory } from "./trajectory.js";
import { initRecordings } from "./recordings.js";
import { initJog } from "./jog.js";
import { fmtNum, fmtVec } from "./util.js";
import { holderName, leaseMethods } from "./lease.js";
import { sceneMethods } from "./scene.js";
import { connectionMethods } from "./connection.js";
import { operatorText } from "./messages.js";
import { initLayout } from "./layout.js";
import { initRunPlots } from "./runplots.js";

const $ = (id) => document.getElementById(id);

/** What each gated action needs: the states that allow it and whether it needs the lease. */
const GATES = {
  enable: { states: ["DISABLED"], lease: true, why: "only from DISABLED" },
  disable: { states: ["ENABLED", "READY", "PAUSED", "FAULT"], lease: true, why: "not while homing or running" },
  home: { states: ["ENABLED", "READY"], lease: true, why: "needs ENABLED or READY (enable first)" },
  reset: { states: ["FAULT"], lease: true, why: "only after a fault" },
  reboot: { states: ["FAULT", "DISABLED"], lease: true, why: "only after a fault or when disabled" },
  pause: { states: ["RUNNING"], lease: true, why: "nothing is running" },
  resume: { states: ["PAUSED"], lease: true, why: "nothing is paused" },
  jog: { states: ["READY"], lease: true, why: "needs READY (home first; not during a run)" },
  run: { states: ["READY"], lease: true, why: "needs READY (home first; not during a run)" },
  replay: { states: null, lease: true },
  image: { states: null, lease: true }, // upload / capture / calibrate need the lease (server rule)
  plan: { states: null, lease: false },
};

class Console {
  constructor() {
    this.api = null;
    this.telemetry = null;
    this.state = "UNKNOWN";
    this.mode = null;
    this.status = null;
    this.tick = null;
    this.haveControl = false;
    this.holder = null;
    this.listeners = {};
    this.tickTimes = []; // [tick, t_s] of the last ticks, for the measured loop rate
    this.lastTickAt = 0;
    this.wsUp = false;
    this.headerDirty = true;
    this.replaying = false;
  }

  on(ev, fn) { (this.listeners[ev] ||= []).push(fn); }
  emit(ev, data) { for (const fn of this.listeners[ev] || []) fn(data); }

  /** The reason without the "now STATE" suffix (for the compact hint line). */
  whyShort(action) {
    const r = this.why(action);
    return r ? r.replace(/ — now [A-Z]+$/, "") : r;
  }

  /** null when allowed, otherwise the reason shown on (tooltip) and next to the control. */
  why(action) {
    const g = GATES[action];
    if (!g) return null;
    const down = this.connWhy();
    if (down) return down;
    if (g.lease && !this.haveControl) {
      return this.holder ? `read-only: control is held by ${holderName(this.holder)}` : "read-only: take control first";
    }
    if (this.state === "UNKNOWN") return "waiting for the robot state";
    if (g.states && !g.states.includes(this.state)) return `${g.why} — now ${this.state}`;
    return null;
  }

  /** Apply a gate to a button: disabled with the reason as its tooltip; returns the reason. */
  gate(btn, action, extraReason = null) {
    const r = extraReason || this.why(action);
    btn.disabled = !!r;
    btn.title = r ? `${btn.textContent.trim()}: ${r}` : "";
    return r;
  }

  // ---- log + errors --------------------------------------------------------------------
  log(level, message, { kind = "", t_s = null } = {}) {
    const list = $("log");
    // Repeats of the same warning (e.g. loop overruns on a busy machine) fold into one row.
    const top = list.firstElementChild;
    const nowMs = performance.now();
    const shape = message.replace(/[-+]?\d+(\.\d+)?/g, "#"); // same message up to its numbers
    if (top && kind && level !== "error" && top.dataset.kind === kind && top.dataset.level === level &&
        top.dataset.shape === shape && nowMs - Number(top.dataset.at) < 10000) {
      const n = Number(top.dataset.count || 1) + 1;
      top.dataset.count = String(n);
      top.dataset.at = String(nowMs);
      top.children[2].textContent = `${message}  (×${n})`;
      return;
    }
    const li = document.createElement("li");
    li.dataset.kind = kind;
    li.dataset.shape = shape;
    li.dataset.at = String(nowMs);
    li.dataset.level = level;
    const now = new Date();
    const ts = now.toLocaleTimeString([], { hour12: false }) + "." + String(now.getMilliseconds()).padStart(3, "0");
    li.innerHTML = `<span class="mono"></span><span class="lvl"></span><span class="msg"></span>`;
    li.children[0].textContent = ts;
    li.children[0].title = t_s != null ? `robot time ${Number(t_s).toFixed(2)} s` : "browser time";
    li.children[1].textContent = level;
    li.children[2].textContent = message;
    if (kind) li.children[2].title = kind;
    list.prepend(li);
    while (list.children.length > 400) list.lastChild.remove();
  }

  /** Show a failed request: the server's message verbatim, in the banner and the log. */
  error(err, what = "") {
    const text = operatorText(err && err.text ? err.text : String(err && err.message ? err.message : err), err);
    const status = err && err.status ? ` [${err.status}]` : "";
    const msg = what ? `${what}: ${text}` : text;
    this.log("error", msg + status, { kind: err && err.kind });
    this.banner(msg, "error");
  }

  banner(text, level = "error", ms = 10000) {
    const b = $("banner");
    b.textContent = text;
    const close = button("×", "banner-close", () => { b.hidden = true; });
    close.setAttribute("aria-label", "Dismiss message");
    b.append(close);
    b.dataset.level = level;
    b.hidden = false;
    clearTimeout(this.bannerTimer);
    if (ms) this.bannerTimer = setTimeout(() => { b.hidden = true; }, ms);
  }

  /** Run an API call with the error shown to the operator; returns the result or null. */
  async call(what, fn) {
    try {
      return await fn();
    } catch (e) {
      this.error(e, what);
      return null;
    }
  }

  // ---- state from telemetry/status -------------------------------------------------------
  setState(s) {
    if (!s || s === this.state) return;
    const prev = this.state;
    this.state = s;
    this.stateAt = performance.now();
    document.title = `${s} · Vertip console`; // visible in the tab strip (FAULT while elsewhere)
    this.headerDirty = true;
    if (prev !== "UNKNOWN") this.log(s === "FAULT" ? "error" : "info", `state ${prev} → ${s}`, { kind: "state" });
    if (s !== "FAULT") this.setFault(null);
    else if (!this.status || this.status.state !== "FAULT") this.setFault({ kind: "", detail: "see the event log" });
    this.emit("state", s);
    this.refreshGates();
  }


  async pollStatus() {
    try {
      const s = await this.api.get("/api/status", { timeoutMs: 3000 });
      this.status = s;
      this.statusOk = true;
      if (s.mode) this.mode = s.mode;
      if (!this.wsUp || performance.now() - this.lastTickAt > 1000) this.setState(s.state);
      if (s.control !== undefined) this.setControl(s.control ? s.control.holder ?? null : null);
      this.setScene(s.viser_url);
      this.setFault(s.state === "FAULT" ? s.fault : null);
      if (!this.historyShown && Array.isArray(s.events)) {
        this.historyShown = true; // what happened before this page opened
        for (const ev of s.events) this.log(ev.level || "info", `(earlier, t=${Number(ev.t_s).toFixed(1)} s) ${ev.message || ev.kind}`, { kind: ev.kind, t_s: ev.t_s });
      }
      this.headerDirty = true;
      this.emit("status", s);
      return "ok";
    } catch (e) {
      this.statusOk = false;
      this.headerDirty = true;
      return e.status === 401 ? "refused" : e.status ? "ok" : "down"; // an HTTP answer means the server is there
    }
  }

  /** The fault stays on screen (its own banner) for as long as the robot is in FAULT. */
  setFault(f) {
    const kindBefore = this.fault ? this.fault.kind : null;
    this.fault = f || null;
    if ((f ? f.kind : null) !== kindBefore) this.emit("gates"); // e.g. Reboot servos only for a servo fault
    const el = $("fault");
    const text = f ? `FAULT — ${f.kind ? f.kind + ": " : ""}${f.detail || ""}. Clear the cause, then press Reset.` : "";
    if (text !== el.textContent) el.textContent = text;
    el.hidden = !f;
  }


  onMessage(m) {
    if (m.type === "hello") {
      if (m.mode) this.mode = m.mode;
      if (m.rate_hz) this.serverRate = m.rate_hz;
      this.setState(m.state);
      if (m.viser_url) this.setScene(m.viser_url);
      if (m.control) this.setControl(m.control.holder || null);
      return;
    }
    if (m.type !== "tick" && m.type !== "replay") {
      if (m.type === "error" && m.detail) this.log("error", m.detail, { kind: m.error });
      return;
    }
    const now = performance.now();
    const replay = !!m.replay || m.type === "replay";
    if (replay) {
      // A replay's ticks drive the charts (and the server drives the scene); the live
      // robot's state, tip and lease keep coming from the live ticks.
      this.lastReplayAt = now;
      if (!this.replaying) { this.replaying = true; $("replay-badge").hidden = false; this.emit("replay-mode", true); }
      this.replayTick = m;
      this.charts.err.push(m.t_s, [m.error_mm]);
      this.charts.theta.push(m.t_s, [m.theta_deg]);
      this.emit("replay-tick", m);
      return;
    }
    this.lastTickAt = now;
    // Loop rate from the server's own tick counter and clock (arrival times bunch up when
    // the browser is busy); gaps in the counter are ticks dropped for this client.
    this.tickTimes.push([m.tick, m.t_s]);
    if (this.tickTimes.length > 41) this.tickTimes.shift();
    if (this.tick && m.tick > this.tick.tick + 1) this.dropped = (this.dropped || 0) + (m.tick - this.tick.tick - 1);
    this.tick = m;
    if (this.replaying && now - this.lastReplayAt > 1500) {
      this.replaying = false; $("replay-badge").hidden = true; this.emit("replay-mode", false);
      this.charts.err.clear(); this.charts.theta.clear();
    }
    this.setState(m.state);
    if (!this.replaying) {
      this.charts.err.push(m.t_s, [m.error_mm]);
      this.charts.theta.push(m.t_s, [m.theta_deg]);
    }
    for (const ev of m.events || []) this.log(ev.level || "info", ev.message || ev.kind, { kind: ev.kind, t_s: ev.t_s });
    this.headerDirty = true;
    this.emit("tick", m);
  }

  /** Header text, once per animation frame at most (ticks may arrive faster). */
  renderHeader() {
    requestAnimationFrame(() => this.renderHeader());
    const now = performance.now();
    const age = now - this.lastTickAt;
    const health = !this.wsUp ? "down" : age < 500 ? "ok" : "stale";
    const conn = $("conn");
    if (conn.dataset.health !== health) this.headerDirty = true;
    if (!this.headerDirty) return;
    this.headerDirty = false;
    const st = $("state");
    st.dataset.state = this.state;
    st.textContent = this.state === "UNKNOWN" ? "—" : this.state;
    const mode = $("mode");
    mode.dataset.mode = this.mode || "";
    mode.textContent = this.mode === "hardware" ? "HARDWARE" : this.mode === "sim" ? "simulator" : "—";
    conn.dataset.health = health;
    conn.textContent = this.conn === "down" ? "SERVER UNREACHABLE" : health === "ok" ? "live" :
      health === "stale" ? `stale ${(age / 1000).toFixed(1)} s` : (this.statusOk ? "telemetry reconnecting" : "server unreachable");
    const tt = this.tickTimes;
    const span = tt.length > 1 ? tt.at(-1)[1] - tt[0][1] : 0;
    const rate = span > 0 ? (tt.at(-1)[0] - tt[0][0]) / span : 0;
    const loop = this.status && this.status.loop;
    const p99 = loop && loop.period_ms_p99 != null ? ` · p99 ${loop.period_ms_p99.toFixed(1)} ms` : "";
    $("rate").textContent = `${health === "ok" ? rate.toFixed(1) : "—"} Hz${p99}`;
    $("rate").title = `Loop rate measured from the telemetry; server loop ${loop ? `${loop.rate_hz} Hz nominal, period p50 ${fmtNum(loop.period_ms_p50, 1)} ms, overruns ${loop.overruns}, missed ticks ${loop.missed_ticks}, scheduling ${loop.scheduling || "?"}${loop.control_pid ? `, control process ${loop.control_pid}` : ", in-process"}` : "unknown"}; ticks dropped for this browser: ${this.dropped || 0}`;
    const t = this.tick;
    $("tip").textContent = t && t.tip_mm ? `tip ${fmtVec(t.tip_mm)} mm` : "tip —";
    if (t) {
      const deg = t.degraded || "ok";
      const tr = $("track");
      tr.dataset.level = deg;
      tr.textContent = !t.degraded ? "tracking —" : deg === "ok" ? "tracking ok" : deg === "hold" ? "tracking: HOLD (markers stale)" : deg === "pause" ? "tracking lost: run paused" : `tracking: ${deg}`;
      const pump = $("pump");
      pump.dataset.on = String(!!t.pump_on);
      pump.textContent = t.pump_on ? "PUMP ON" : "pump off";
    }
    if (t) {
      $("err-now").textContent = fmtNum(t.error_mm, 2) + " mm";
      $("theta-now").textContent = fmtNum(t.theta_deg, 2) + "°";
      const live = health === "ok";
      $("live-err").textContent = live ? fmtNum(t.error_mm, 2) : "—";
      $("live-theta").textContent = live ? fmtNum(t.theta_deg, 2) : "—";
      const truth = t.truth; // simulator only, labelled as such
      $("truth").hidden = !truth;
      if (truth) {
        $("truth-err").textContent = live && truth.error_mm != null ? fmtNum(truth.error_mm, 2) : "—";
        $("truth-theta").textContent = live ? fmtNum(truth.theta_deg, 2) : "—";
      }
    }
  }

  renderHint() {
    const parts = [];
    // A servo hardware error (overload, overheating) is latched in the servo: only a reboot clears it.
    $("btn-reboot").hidden = !(this.state === "FAULT" && this.fault && this.fault.kind === "servo");
    for (const [id, action] of [["btn-enable", "enable"], ["btn-home", "home"], ["btn-reset", "reset"], ["btn-disable", "disable"],
      ["btn-reboot", "reboot"]]) {
      const r = this.gate($(id), action);
      if (r && !$(id).hidden && !r.startsWith("read-only") && action !== "disable") parts.push(`${$(id).textContent} ${this.whyShort(action)}`);
    }
    const next = { DISABLED: "Next: Enable", ENABLED: "Next: Home", READY: "Ready: jog, plan suction or run a trajectory",
      RUNNING: "Running — Pause or ABORT (Esc)", PAUSED: "Paused — Resume or ABORT",
      FAULT: $("btn-reboot").hidden ? "Fault — clear the cause, then Reset" : "Servo error — Reboot servos, then Reset and Home",
      HOMING: "Homing…" }[this.state];
    $("hint").textContent = this.conn === "down" ? "No connection to the console server — the page retries on its own" :
      [next, ...parts].filter(Boolean).join("  ·  ");
  }

  /** POST a state request; the answer's state is used only if no newer tick has arrived. */
  async command(path, what, body = {}) {
    const sentAt = performance.now();
    const s = await this.call(what, () => this.api.post(path, body));
    if (s && s.state && this.lastTickAt < sentAt) this.setState(s.state);
    return s;
  }

  async abort(source) {
    this.abortAt = performance.now();
    this.log("warning", `ABORT requested (${source})`, { kind: "abort" });
    // The socket path lands on the next tick even if REST is slow; REST confirms.
    const sent = this.telemetry && this.telemetry.send({ type: "abort" });
    try {
      await this.api.post("/api/abort", { reason: `operator (${source})` }, { timeoutMs: 3000 });
    } catch (e) {
      if (e instanceof ApiError && e.status === 409) this.log("info", `abort: ${e.text}`, { kind: "abort" });
      else if (!sent) this.error(e, "ABORT");
      else this.log("warning", `abort over REST failed (${e.text}); sent over telemetry`, { kind: "abort" });
    }
  }
}

Object.assign(Console.prototype, leaseMethods, sceneMethods, connectionMethods);

function button(text, cls, onclick) {
  const b = document.createElement("button");
  b.type = "button"; b.className = cls; b.textContent = text; b.addEventListener("click", onclick);
  return b;
}

function showGate(reason) {
  $("app").hidden = true;
  $("gate").hidden = false;
  $("gate-reason").textContent = reason || "";
  $("gate-form").onsubmit = (e) => {
    e.preventDefault();
    const t = $("gate-token").value.trim();
    if (t) { setToken(t); window.location.reload(); }
  };
}

function initTabs() {
  const tabs = Array.from(document.querySelectorAll('[role="tab"]'));
  const select = (tab) => {
    for (const t of tabs) {
      const on = t === tab;
      t.setAttribute("aria-selected", String(on));
      t.tabIndex = on ? 0 : -1;
      $(t.getAttribute("aria-controls")).hidden = !on;
    }
    tab.dispatchEvent(new CustomEvent("tab-shown", { bubbles: true }));
  };
  tabs.forEach((t, i) => {
    t.addEventListener("click", () => select(t));
    t.addEventListener("keydown", (e) => {
      if (e.key === "ArrowRight" || e.key === "ArrowLeft") {
        e.preventDefault(); e.stopPropagation();
        const n = tabs[(i + (e.key === "ArrowRight" ? 1 : tabs.length - 1)) % tabs.length];
        select(n); n.focus();
      }
    });
  });
}

async function boot() {
  const token = takeToken();
  if (!token) { showGate(""); return; }
  const app = new Console();
  window.vertip = app; // for debugging from the devtools console (and the browser tests)
  app.api = new Api({ token, name: `browser on ${navigator.platform || "unknown"}` });
  app.initConnection();
  app.onRefused = (e) => {
    forgetToken();
    console.warn("token refused:", e.text);
    showGate("The console server did not accept this page's token; it was probably restarted with a new one. " +
      "Open the address it printed, or paste the new token below. This page has stopped talking to the server.");
  };
  app.api.onUnauthorized = (e) => app.refused(e);
  try {
    await app.api.get("/api/status", { timeoutMs: 5000 });
  } catch (e) {
    if (e.status === 401) return; // gate already shown
    // unreachable: start anyway, the header shows it and the loops retry
  }
  $("gate").hidden = true;
  $("app").hidden = false;
  initTabs();
  const sceneOn = $("scene-on");
  sceneOn.checked = localStorage.getItem("vertip.scene") !== "off";
  sceneOn.addEventListener("change", () => {
    localStorage.setItem("vertip.scene", sceneOn.checked ? "on" : "off");
    app.showScene(sceneOn.checked);
  });

  app.charts = {
    err: new StripChart($("chart-err"), { series: [{ label: "error", color: "#0b7a75" }], band: { lo: 0, hi: 5 }, unit: "mm", yMaxMin: 6 }),
    theta: new StripChart($("chart-theta"), { series: [{ label: "Θ", color: "#2f6fb0" }], band: { lo: 0, hi: 6 }, unit: "°", yMaxMin: 8 }),
  };
  for (const lvl of ["info", "warning", "error"]) {
    $(`log-${lvl}`).addEventListener("change", (e) => {
      if (e.target.checked) delete $("log").dataset[`hide${cap(lvl)}`]; else $("log").dataset[`hide${cap(lvl)}`] = "1";
    });
  }

  // header buttons
  const act = (id, path, what) => $(id).addEventListener("click", () => app.command(path, what));
  act("btn-enable", "/api/enable", "Enable");
  act("btn-home", "/api/home", "Home");
  act("btn-reset", "/api/reset", "Reset");
  act("btn-disable", "/api/disable", "Disable");
  act("btn-reboot", "/api/servos/reboot", "Reboot servos");
  $("btn-abort").addEventListener("click", () => app.abort("button"));
  window.addEventListener("keydown", (e) => {
    if (e.key === "Escape") { e.preventDefault(); app.abort("Esc key"); }
  }, { capture: true });
  // Keys typed inside the 3-D iframe never reach this page: take keyboard focus back as soon
  // as the scene grabs it (mouse orbit/zoom in the scene do not need focus), so Esc always aborts.
  window.addEventListener("blur", () => setTimeout(() => {
    if (document.activeElement === $("scene")) {
      $("main").focus({ preventScroll: true });
      app.log("info", "keyboard focus kept on the console so Esc still aborts (mouse works in the 3-D view)", { kind: "focus" });
    }
  }, 0));
  app.on("gates", () => app.renderHint());

  app.telemetry = new Telemetry(app.api, {
    onMessage: (m) => app.onMessage(m),
    onStatus: (s) => {
      if (s.connected !== app.wsUp) {
        app.log(s.connected ? "info" : "warning", s.connected ? "telemetry connected" : `telemetry lost: ${s.lastError || "closed"}; reconnecting`, { kind: "link" });
      }
      const lost = app.wsUp && !s.connected;
      app.wsUp = s.connected;
      app.headerDirty = true;
      // the socket closing is the first sign of a dead server (or a refused token): ask now
      if (lost || s.code === 4401 || s.code === 1008) app.pollNow();
    },
  });

  initLayout(app);
  initJog(app);
  initSuction(app);
  initTrajectory(app);
  initRecordings(app);
  initRunPlots(app);

  app.renderControl();
  app.renderHint();
  app.renderHeader();
  await app.acquireControl(false);
  app.telemetry.start();
  app.startPolling();
  app.beatTimer = setInterval(() => app.heartbeat(), 250);
  window.addEventListener("pagehide", () => {
    if (!app.haveControl) return;
    fetch("/api/control/release", { method: "POST", keepalive: true, headers: { ...app.api.headers(), "Content-Type": "application/json" },
      body: JSON.stringify({ client_id: app.api.client }) }).catch(() => {});
  });
  app.log("info", `console opened (client ${app.api.client})`, { kind: "page" });
}

function cap(s) { return s[0].toUpperCase() + s.slice(1); }

boot();
