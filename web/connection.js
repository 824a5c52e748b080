// Honest connection state (mixed into the Console): is the server answering, and does it
// accept our token?
//
//   "connecting"  page just opened, no answer yet
//   "ok"          /api/status answers 200
//   "down"        the server cannot be reached (network error or timeout): a prominent banner,
//                 every control that needs the server disabled (with the reason), ABORT stays
//                 visible and says it cannot reach the robot; /api/status is polled with
//                 exponential back-off and the page recovers on its own when the server returns
//   "refused"     the server answered 401 to our token (e.g. it restarted with a new one): the
//                 token gate is shown once and everything stops (no polling, no heartbeat, no
//                 telemetry reconnects) until the operator pastes a token or reopens the URL
const $ = (id) => document.getElementById(id);

export const POLL_OK_MS = 1000;
export const POLL_BACKOFF_MS = [1000, 2000, 4000, 5000]; // after 1, 2, 3, >= 4 failures in a row

/** Controls that work without the server (tabs, local view options, the log filters...). */
const LOCAL = "[data-local], [role='tab'], #btn-abort, .banner-close";

export const connectionMethods = {
  initConnection() {
    this.conn = "connecting";
    this.pollFailures = 0;
    this.stopped = false;
    this.offlineDisabled = new Set();
  },

  /** The reason a server-bound control is unusable right now, or null. */
  connWhy() {
    if (this.conn === "down") return "no connection to the console server (retrying on its own)";
    if (this.conn === "refused") return "the server refused this page's token";
    return null;
  },

  /** Poll /api/status now and keep polling: every 1 s while it answers, backing off while it does not. */
  startPolling() {
    this.pollNow();
  },

  pollNow() {
    clearTimeout(this.pollTimer);
    if (this.stopped) return;
    if (this.pollBusy) { this.pollAgain = true; return; }
    this.pollBusy = true;
    this.pollStatus().then((r) => {
      this.pollBusy = false;
      // A slow answer from a server whose telemetry is still streaming is not a dead server:
      // only a failed poll with no fresh tick (the socket closes at once when the server dies) is.
      if (r === "down" && this.wsUp && performance.now() - this.lastTickAt < 2000) r = "slow";
      if (this.stopped) return;
      if (r === "ok") { this.pollFailures = 0; this.setConn("ok"); }
      else if (r === "down") { this.pollFailures += 1; this.setConn("down"); }
      const delay = r === "ok" || r === "slow" ? POLL_OK_MS : POLL_BACKOFF_MS[Math.min(this.pollFailures, POLL_BACKOFF_MS.length) - 1];
      this.nextPollMs = delay;
      if (this.pollAgain) { this.pollAgain = false; this.pollNow(); return; }
      this.pollTimer = setTimeout(() => this.pollNow(), delay);
    });
  },

  setConn(c) {
    if (c === this.conn) return;
    const prev = this.conn;
    this.conn = c;
    document.body.dataset.conn = c;
    this.headerDirty = true;
    const banner = $("conn-banner");
    const note = $("abort-note");
    if (c === "down") {
      banner.hidden = false;
      $("conn-banner-text").textContent = "No connection to the console server. The robot's state shown here is " +
        "the last one received and may be out of date. Controls are disabled; the page retries on its own. " +
        "If the robot must stop now, use the hardware emergency stop.";
      note.hidden = false;
      $("btn-abort").title = "ABORT cannot reach the robot right now (no connection to the console server); it is retried when pressed";
      this.disableOffline(true);
      this.log("error", "lost the connection to the console server; retrying", { kind: "link" });
    } else if (c === "ok") {
      banner.hidden = true;
      note.hidden = true;
      $("btn-abort").title = "Abort: stop the run, pump off, hold the pose (Esc)";
      this.disableOffline(false);
      if (prev === "down") {
        this.log("info", "connection to the console server is back", { kind: "link" });
        if (this.telemetry && !this.telemetry.connected) this.telemetry.reconnectNow();
        if (this.wantControl && !this.haveControl) this.acquireControl(false);
      }
    }
    this.renderControl();
    this.refreshGates();
  },

  /** Disable every server-bound control (remembering which were enabled) or give them back. */
  disableOffline(off) {
    if (off) {
      for (const el of document.querySelectorAll("#app button, #app input, #app select")) {
        if (el.matches(LOCAL) || el.closest("[data-local]") || el.disabled) continue;
        el.disabled = true;
        el.dataset.offlineTitle = el.title || "";
        el.title = `${(el.textContent || el.getAttribute("aria-label") || "").trim()}: no connection to the console server`;
        this.offlineDisabled.add(el);
      }
      for (const f of document.querySelectorAll("#app label.btn.file")) f.classList.add("disabled");
    } else {
      for (const el of this.offlineDisabled) {
        el.disabled = false;
        el.title = el.dataset.offlineTitle || "";
      }
      this.offlineDisabled.clear();
      for (const f of document.querySelectorAll("#app label.btn.file")) f.classList.remove("disabled");
    }
  },

  /** The token was refused: show the gate once and stop every request this page makes. */
  refused(err) {
    if (this.stopped) return;
    this.stopped = true;
    this.conn = "refused";
    document.body.dataset.conn = "refused";
    clearTimeout(this.pollTimer);
    clearInterval(this.beatTimer);
    if (this.telemetry) this.telemetry.stop();
    if (this.beatWorker) { this.beatWorker.postMessage({ type: "stop" }); this.beatWorker.terminate(); this.beatWorker = null; }
    this.haveControl = false;
    const frame = $("scene");
    if (frame) frame.removeAttribute("src"); // the 3-D view goes too (it would keep rendering behind the gate)
    this.onRefused(err);
  },
};
