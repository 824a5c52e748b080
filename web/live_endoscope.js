// Live endoscope view (read-only for every viewer): the server's MJPEG stream with its overlays
// (planned region, path and progress, tip, measured blood), the measurement and stream stats,
// and, on the simulator, "Reset field" with a named scene. Self-contained: include it with
// <script type="module" src="static/live_endoscope.js"> and a <section id="live-endoscope">.
import { mountSuctionLive } from "./suction_live.js";

const TOKEN_KEY = "vertip.token";
const LEASE_KEY = "vertip.lease";  // the page's control lease (api.js keeps it): operator actions send it

function token() {
  return sessionStorage.getItem(TOKEN_KEY) || new URL(location.href).searchParams.get("token") || "";
}

export async function api(path, opts = {}) {
  const lease = sessionStorage.getItem(LEASE_KEY);
  const r = await fetch(path, {
    ...opts,
    headers: { Authorization: `Bearer ${token()}`, "Content-Type": "application/json",
               ...(lease ? { "X-Lease": lease } : {}), ...(opts.headers || {}) },
  });
  const body = await r.json().catch(() => ({}));
  if (!r.ok) { const e = new Error(body.detail || `${r.status}`); e.status = r.status; throw e; }
  return body;
}

function el(tag, attrs = {}, text = "") {
  const e = document.createElement(tag);
  Object.entries(attrs).forEach(([k, v]) => e.setAttribute(k, v));
  if (text) e.textContent = text;
  return e;
}

export function mountLiveEndoscope(root) {
  root.replaceChildren();
  const img = el("img", { id: "live-endo-img", alt: "Live endoscope view with the planned path and the measured blood",
                          width: "640", height: "480" });
  img.style.maxWidth = "100%";
  const info = el("p", { id: "live-endo-info", class: "muted mono", "aria-live": "polite" }, "connecting…");
  const row = el("div", { class: "row wrap" });
  const start = el("button", { class: "btn", id: "live-endo-toggle" }, "Pause view");
  const scene = el("select", { id: "live-endo-scene", "aria-label": "Field scene" });
  const reset = el("button", { class: "btn", id: "live-endo-reset" }, "Reset field");
  const resetInfo = el("span", { id: "live-endo-reset-status", class: "muted", "aria-live": "polite" });
  row.append(start, scene, reset, resetInfo);
  root.append(el("h3", {}, "Live endoscope"), img, info, row);
  const after = mountSuctionLive(root, api);  // run summary and re-plan proposals
  let on = true;
  const connect = () => { img.src = `/api/endoscope/stream.mjpg?token=${encodeURIComponent(token())}&t=${Date.now()}`; };
  start.onclick = () => {
    on = !on;
    start.textContent = on ? "Pause view" : "Resume view";
    if (on) connect(); else img.removeAttribute("src");
  };
  img.onerror = () => { img.removeAttribute("src"); };  // the poll reconnects once the server answers again
  let scenes = "pending";  // "pending" | "asking" | "loaded" | "none" (hardware: no simulated field)
  const loadScenes = () => { scenes = "asking"; return api("/api/suction/field").then((f) => {
    scene.replaceChildren(...f.scenes.map((s) => el("option", { value: s.name, title: s.description }, s.name)));
    scene.value = f.scene;
    scenes = "loaded";
  }).catch((e) => {  // 404: no field on this rig; anything else (busy, restarting): the poll asks again
    if (e.status === 404) { scenes = "none"; scene.hidden = true; reset.hidden = true; } else scenes = "pending";
  }); };
  reset.onclick = async () => {
    try {
      const r = await api("/api/suction/field/reset", { method: "POST", body: JSON.stringify({ scene: scene.value }) });
      resetInfo.textContent = `field reset: ${r.scene}`;
    } catch (e) { resetInfo.textContent = `reset refused: ${e.message}`; }
  };
  // the page's connection state: no requests while its token gate is up or the server is down
  const quiet = () => { const g = document.getElementById("gate"); return (g && !g.hidden) || document.body.dataset.conn === "down"; };
  const poll = async () => {
    if (quiet()) { if (img.getAttribute("src")) img.removeAttribute("src"); return; }
    if (on && !img.getAttribute("src")) connect();
    if (scenes === "pending") loadScenes();
    try {
      const s = await api("/api/endoscope/status");
      after.update(s);
      document.dispatchEvent(new CustomEvent("vertip:endoscope-status", { detail: s }));  // suction.js: live progress
      const m = s.measurement;
      const fps = s.fps_sent == null ? "—" : s.fps_sent.toFixed(1);
      info.textContent = (m ? `blood ${m.area_mm2.toFixed(0)} mm² · remaining ${(100 * m.remaining_fraction).toFixed(0)} %`
                            : "measuring…") + ` · ${fps} fps · encode p95 ${s.encode_latency_p95_ms ?? "—"} ms`
                         + (s.error ? ` · ${s.error}` : "");
    } catch (e) {
      info.textContent = `live view unavailable: ${e.message}`;
      if (e.status === 401) img.removeAttribute("src");  // the page's token gate takes over
    }
  };
  connect();
  poll();
  return setInterval(poll, 1000);
}

const root = document.getElementById("live-endoscope");
if (root) {
  const start = () => { if (token()) mountLiveEndoscope(root); else setTimeout(start, 2000); };
  start();
}
