// Control lease (mixed into the Console): acquire, release, heartbeat (WS from the page,
// REST from a worker), read-only view and who holds control.
import { ApiError } from "./api.js";

const $ = (id) => document.getElementById(id);

export function holderName(h) {
  if (!h) return "nobody";
  return h.name && h.name !== h.client_id ? `'${h.name}' (${h.client_id})` : `client ${h.client_id}`;
}

function button(text, cls, onclick) {
  const b = document.createElement("button");
  b.type = "button"; b.className = cls; b.textContent = text; b.addEventListener("click", onclick);
  return b;
}

export const leaseMethods = {
  setControl(holder) {
    const mine = !!holder && !!this.api.lease && holder.client_id === this.api.holderId;
    const changed = mine !== this.haveControl || JSON.stringify(holder) !== JSON.stringify(this.holder);
    this.holder = holder;
    if (mine !== this.haveControl) {
      this.haveControl = mine;
      this.log(mine ? "info" : "warning", mine ? "this browser holds control" :
        (holder ? `read-only: control is held by ${holderName(holder)}` : "control released"), { kind: "lease" });
    }
    if (holder && !mine) this.wantControl = false; // someone else has it now: only an explicit "Take control"
    if (changed) { this.renderControl(); this.refreshGates(); }
    // Our lease lapsed (e.g. the tab stalled) and nobody else took it: take it back.
    if (!holder && this.wantControl && !this.acquiring) this.acquireControl(false);
  },

  renderControl() {
    const el = $("control");
    el.dataset.readonly = String(!this.haveControl);
    el.textContent = "";
    if (this.conn === "down") { // nothing about the lease can be known without the server
      el.dataset.readonly = "true";
      el.textContent = "Connection lost: control of the robot cannot be confirmed.";
      return;
    }
    if (this.haveControl) {
      el.textContent = "You have control of the robot.";
      const rel = button("Release control", "btn small subtle", () => this.releaseControl());
      el.append(" ", rel);
    } else {
      el.textContent = this.holder
        ? `Read-only view — control is held by ${holderName(this.holder)}. You can still ABORT.`
        : "Read-only view — nobody holds control.";
      const take = button("Take control", "btn small", () => this.acquireControl(true));
      take.id = "btn-take-control";
      if (this.holder) { take.disabled = true; take.title = `held by ${holderName(this.holder)}`; }
      el.append(" ", take);
    }
  },

  refreshGates() { this.emit("gates"); },

  async acquireControl(userAsked = false) {
    this.acquiring = true;
    try {
      const r = await this.api.acquire();
      this.wantControl = true; // from now on, a lapsed lease is re-taken automatically
      this.setControl(r && r.holder ? r.holder : null);
    } catch (e) {
      if (e instanceof ApiError && e.status === 409) {
        this.wantControl = false; // someone else has it: never grab it back without being asked
        this.setControl(e.body.holder || null);
        if (userAsked) this.error(e, "Take control");
        else this.log("warning", e.text, { kind: "lease" });
      } else if (!(e instanceof ApiError && e.status === 401)) {
        this.error(e, "Take control");
      }
    } finally {
      this.acquiring = false;
    }
  },

  async releaseControl() {
    this.wantControl = false;
    await this.call("Release control", () => this.api.release());
    this.setControl(null);
  },

  /** Keep the lease alive: over the socket every 250 ms from the page, and over REST from a
   *  worker (not throttled when the tab is hidden); REST from the page if workers fail. */
  heartbeat() {
    this.syncBeatWorker();
    if (!this.haveControl || this.conn === "down" || this.stopped) return;
    const msg = { type: "heartbeat", lease: this.api.lease };
    const sent = this.telemetry && this.telemetry.send(msg);
    if (this.beatWorker && this.workerAlive()) return;
    if (sent) {
      this.wsBeats = (this.wsBeats || 0) + 1;
      if (this.wsBeats % 4) return; // REST every ~1 s as well: renews even if WS beats are ignored
    }
    if (this.beatInFlight) return;
    this.beatInFlight = true;
    this.api.heartbeat()
      .then((r) => { if (r && r.renewed === false) this.setControl(r.holder || null); })
      .catch((e) => {
        if (e instanceof ApiError && e.status === 409) { this.setControl(e.body.holder || null); this.log("warning", e.text, { kind: "lease" }); }
      })
      .finally(() => { this.beatInFlight = false; });
  },

  /** The worker was started and is answering (or only just started). */
  workerAlive() {
    const now = performance.now();
    return !!this.workerStarted && (now - this.workerStarted < 1500 || now - (this.lastWorkerBeat || 0) < 1500);
  },

  syncBeatWorker() {
    if (typeof Worker === "undefined") return;
    if (!this.beatWorker) {
      try {
        this.beatWorker = new Worker(new URL("./heartbeat-worker.js", import.meta.url));
      } catch { this.beatWorker = null; return; }
      this.beatWorker.onmessage = (e) => {
        const m = e.data;
        if (!m || m.type !== "beat") return;
        this.lastWorkerBeat = performance.now();
        if (m.status === 401) { this.refused({ text: (m.body && m.body.detail) || "401 Unauthorized", status: 401 }); return; }
        if (m.status === 409 || (m.status === 200 && m.body && m.body.renewed === false)) {
          if (this.haveControl) this.log("warning", m.body && m.body.detail ? m.body.detail : "control lease lost", { kind: "lease" });
          this.setControl((m.body && m.body.holder) || null);
        }
      };
    }
    const want = this.haveControl && this.conn !== "down"; // no 4 Hz beats into a dead server
    if (want && this.workerStarted && this.workerLease !== this.api.lease) { // a new lease: new headers
      this.workerStarted = 0;
      this.beatWorker.postMessage({ type: "stop" });
    }
    if (want && !this.workerStarted) {
      this.workerStarted = performance.now();
      this.workerLease = this.api.lease;
      this.beatWorker.postMessage({ type: "start", url: new URL("/api/control/heartbeat", window.location.href).toString(),
        headers: { ...this.api.headers(), "Content-Type": "application/json" }, interval_ms: 250 });
    } else if (!want && this.workerStarted) {
      this.workerStarted = 0;
      this.beatWorker.postMessage({ type: "stop" });
    }
  },
};
