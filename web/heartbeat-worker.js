// Control-lease heartbeat in a worker: timers in a hidden tab's page are throttled to
// about 1 Hz, which would look like operator silence (> 1 s pauses a browser-started run).
// Worker timers keep their rate, so a backgrounded console keeps its lease.
let cfg = null;
let timer = 0;
let inFlight = false;

onmessage = (e) => {
  const m = e.data || {};
  if (m.type === "start") {
    cfg = m;
    clearInterval(timer);
    timer = setInterval(beat, m.interval_ms || 250);
    beat();
  } else if (m.type === "stop") {
    clearInterval(timer);
    timer = 0;
    cfg = null;
  }
};

async function beat() {
  if (inFlight || !cfg) return;
  inFlight = true;
  const ctl = new AbortController();
  const t = setTimeout(() => ctl.abort(), 2000);
  try {
    const r = await fetch(cfg.url, { method: "POST", headers: cfg.headers, signal: ctl.signal,
      body: "{}" }); // the lease secret travels in the X-Lease header
    const body = await r.json().catch(() => null);
    postMessage({ type: "beat", status: r.status, body });
  } catch (err) {
    postMessage({ type: "beat", status: 0, error: String(err) });
  } finally {
    clearTimeout(t);
    inFlight = false;
  }
}
