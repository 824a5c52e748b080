// Jog pad: small tip steps in the RCM frame (tip kept vertical by the server), from the
// buttons or the keyboard, repeating while held. One request in flight at a time, so
// holding never queues up motion the operator no longer wants.
import { fmtNum } from "./util.js";

const KEYS = {
  ArrowRight: [1, 0, 0], ArrowLeft: [-1, 0, 0], ArrowUp: [0, 1, 0], ArrowDown: [0, -1, 0],
  PageDown: [0, 0, 1], PageUp: [0, 0, -1],
};
const REPEAT_MS = 150;

export function initJog(app) {
  const $ = (id) => document.getElementById(id);
  const buttons = Array.from(document.querySelectorAll("[data-jog]"));
  let held = null; // {dir, el, timer}
  let inFlight = false;
  // Steps are sent as absolute targets: from the last target while the operator keeps
  // jogging, else from the measured tip. (A relative delta_mm is applied by the server to
  // its commanded pose, which carries the closed-loop correction and drifts.)
  let ref = null;
  let refAt = 0;
  const REF_KEEP_MS = 1500;

  async function step(dir) {
    if (inFlight) return;
    const r = app.why("jog");
    if (r) { stop(); return; }
    const s = Number($("jog-step").value);
    const tip = app.tick && app.tick.tip_mm;
    const base = ref && performance.now() - refAt < REF_KEEP_MS ? ref : tip;
    if (!base) { app.banner("Jog: no tip position yet (waiting for telemetry)", "warning"); stop(); return; }
    // Holding a key must not run ahead of the robot: at most ~1.5 steps between target and tip,
    // so the tip stops close to where it is when the key is released.
    if (base === ref && tip && Math.hypot(ref[0] - tip[0], ref[1] - tip[1], ref[2] - tip[2]) > 1.5 * s + 0.5) return;
    inFlight = true;
    try {
      const target = base.map((v, i) => Math.round((v + dir[i] * s) * 1000) / 1000);
      const res = await app.api.post("/api/jog", { target_mm: target }, { timeoutMs: 3000 });
      ref = res && Array.isArray(res.target_mm) ? res.target_mm : target;
      refAt = performance.now();
      if (res && res.reachable === false) app.log("warning", `jog target unreachable, projected by ${fmtNum(res.projected_mm, 1)} mm`, { kind: "jog" });
      else if (res && res.projected_mm > 0.05) app.log("info", `jog target projected onto the workspace by ${fmtNum(res.projected_mm, 1)} mm`, { kind: "jog" });
    } catch (e) {
      stop();
      app.error(e, "Jog");
    } finally {
      inFlight = false;
    }
  }

  function start(dir, el) {
    stop();
    held = { dir, el, timer: setInterval(() => step(dir), REPEAT_MS) };
    if (el) el.classList.add("held");
    step(dir);
  }
  function stop() {
    if (!held) return;
    clearInterval(held.timer);
    if (held.el) held.el.classList.remove("held");
    held = null;
  }

  for (const b of buttons) {
    const dir = b.dataset.jog.split(",").map(Number);
    b.addEventListener("pointerdown", (e) => { if (b.disabled) return; e.preventDefault(); b.setPointerCapture?.(e.pointerId); start(dir, b); });
    for (const ev of ["pointerup", "pointercancel", "lostpointercapture"]) b.addEventListener(ev, stop);
    b.addEventListener("keydown", (e) => { if ((e.key === " " || e.key === "Enter") && !e.repeat) { e.preventDefault(); start(dir, b); } });
    b.addEventListener("keyup", (e) => { if (e.key === " " || e.key === "Enter") stop(); });
  }
  window.addEventListener("blur", stop);
  document.addEventListener("visibilitychange", () => { if (document.hidden) stop(); });

  window.addEventListener("keydown", (e) => {
    const dir = KEYS[e.key];
    if (!dir || e.altKey || e.ctrlKey || e.metaKey) return;
    const t = e.target;
    if (t && (t.isContentEditable || ["INPUT", "SELECT", "TEXTAREA"].includes(t.tagName) || t.getAttribute("role") === "tab")) return;
    e.preventDefault();
    if (e.repeat) return;
    const r = app.why("jog");
    if (r) { $("jog-why").textContent = `Jog: ${r}`; return; }
    const el = buttons.find((b) => b.dataset.jog === dir.join(","));
    start(dir, el);
  });
  window.addEventListener("keyup", (e) => { if (KEYS[e.key]) stop(); });

  const gates = () => {
    let r = null;
    for (const b of buttons) r = app.gate(b, "jog");
    $("jog-why").textContent = r ? `Jog: ${r}` : "";
    if (r) stop();
  };
  app.on("gates", gates);
  gates();

  app.on("tick", (m) => {
    if (app._jogFrame) return;
    app._jogFrame = requestAnimationFrame(() => {
      app._jogFrame = 0;
      const t = app.tick;
      if (!t || !t.tip_mm) return;
      const [x, y, z] = t.tip_mm;
      $("jog-pos").textContent = `x ${fmtNum(x, 1)}  y ${fmtNum(y, 1)}  z ${fmtNum(z, 1)} mm`;
      $("jog-theta").textContent = `Θ ${fmtNum(t.theta_deg, 2)}°  h ${fmtNum(t.h_mm, 1)} mm`;
    });
  });
}
