// REST + WebSocket client for the Vertip console API (see /work/notes/API.md).
// Owns the access token (sessionStorage, stripped from the address bar), the client id
// used for the control lease, and the telemetry socket with reconnect.

const TOKEN_KEY = "vertip.token";
const CLIENT_KEY = "vertip.client_id";
const LEASE_KEY = "vertip.lease"; // the control-lease secret: sent as X-Lease, shown nowhere
const HOLDER_KEY = "vertip.lease_holder"; // our public holder id (what status shows)

/** Read ?token= from the URL once, keep it in sessionStorage, remove it from the address bar. */
export function takeToken(loc = window.location, hist = window.history) {
  const url = new URL(loc.href);
  const fromUrl = url.searchParams.get("token");
  if (fromUrl) {
    sessionStorage.setItem(TOKEN_KEY, fromUrl);
    url.searchParams.delete("token");
    hist.replaceState(null, "", url.pathname + (url.search ? url.search : "") + url.hash);
  }
  return sessionStorage.getItem(TOKEN_KEY);
}

export function forgetToken() {
  sessionStorage.removeItem(TOKEN_KEY);
}

export function setToken(token) {
  sessionStorage.setItem(TOKEN_KEY, token);
}

/** A random id per browser tab (sessionStorage is per tab), reused across reloads. */
export function clientId() {
  let id = sessionStorage.getItem(CLIENT_KEY);
  if (!id) {
    const bytes = new Uint8Array(6);
    crypto.getRandomValues(bytes);
    id = "web-" + Array.from(bytes, (b) => b.toString(16).padStart(2, "0")).join("");
    sessionStorage.setItem(CLIENT_KEY, id);
  }
  return id;
}

/** An HTTP error from the server; `detail` is the server's message, shown verbatim. */
export class ApiError extends Error {
  constructor(status, body, path) {
    const detail = (body && (body.detail || body.message)) || `HTTP ${status}`;
    super(typeof detail === "string" ? detail : JSON.stringify(detail));
    this.status = status;
    this.body = body || {};
    this.path = path;
    this.kind = this.body.error || "http";
    this.field = this.body.field || null;
  }
  /** The operator-facing text: the server's own words, plus the field it names. */
  get text() {
    let t = this.message;
    if (this.field && !t.includes(this.field)) t += ` (field: ${this.field})`;
    return t;
  }
}

/** Network failure (server unreachable): distinct from an HTTP answer. */
export class NetworkError extends Error {
  constructor(path, cause) {
    super(`cannot reach the console server (${path}): ${cause && cause.message ? cause.message : cause}`);
    this.path = path;
    this.status = 0;
  }
  get text() { return this.message; }
}

export class Api {
  constructor({ base = "", token, client = clientId(), name = "browser" } = {}) {
    this.base = base;
    this.token = token;
    this.client = client;
    this.name = name;
    this.onUnauthorized = null; // set by the app: called on any 401
    this.lease = sessionStorage.getItem(LEASE_KEY); // per tab, survives a reload
    this.holderId = sessionStorage.getItem(HOLDER_KEY);
    this.streamId = null; // this tab's telemetry stream (from the socket's hello): replays play there only
  }

  headers(extra = {}) {
    const h = { ...extra };
    if (this.token) h.Authorization = `Bearer ${this.token}`;
    if (this.lease) h["X-Lease"] = this.lease;
    return h;
  }

  setLease(secret, holderId) {
    this.lease = secret || null;
    this.holderId = secret ? holderId || null : null;
    if (this.lease) { sessionStorage.setItem(LEASE_KEY, this.lease); sessionStorage.setItem(HOLDER_KEY, this.holderId || ""); }
    else { sessionStorage.removeItem(LEASE_KEY); sessionStorage.removeItem(HOLDER_KEY); }
  }

  async request(method, path, { json, form, raw = false, timeoutMs = 10000 } = {}) {
    const opts = { method, headers: this.headers() };
    if (json !== undefined) {
      opts.headers["Content-Type"] = "application/json";
      opts.body = JSON.stringify(json);
    } else if (form !== undefined) {
      opts.body = form; // the browser sets the multipart boundary
    }
    const ctl = new AbortController();
    const timer = setTimeout(() => ctl.abort(), timeoutMs);
    opts.signal = ctl.signal;
    let res;
    try {
      res = await fetch(this.base + path, opts);
    } catch (e) {
      throw new NetworkError(path, e.name === "AbortError" ? new Error(`no answer in ${timeoutMs} ms`) : e);
    } finally {
      clearTimeout(timer);
    }
    if (!res.ok) {
      let body = null;
      const text = await res.text().catch(() => "");
      try { body = JSON.parse(text); } catch { body = { detail: text || res.statusText }; }
      const err = new ApiError(res.status, body, path);
      if (res.status === 401 && this.onUnauthorized) this.onUnauthorized(err);
      throw err;
    }
    if (raw) return res;
    if (res.status === 204) return null;
    const ct = res.headers.get("content-type") || "";
    return ct.includes("json") ? res.json() : res.text();
  }

  get(path, o) { return this.request("GET", path, o); }
  post(path, json = {}, o = {}) { return this.request("POST", path, { ...o, json }); }

  // --- control lease -------------------------------------------------------------------
  async acquire() {
    const r = await this.post("/api/control/acquire", { client_id: "browser", name: this.name });
    const id = r && r.holder ? r.holder.client_id : null;
    if (r && r.lease) this.setLease(r.lease, id); // a new lease; null = our own lease renewed
    else if (id) this.holderId = id;
    return r;
  }
  async release() { try { return await this.post("/api/control/release", {}); } finally { this.setLease(null); } }
  heartbeat() { return this.post("/api/control/heartbeat", {}, { timeoutMs: 2000 }); }

  /** Fetch a binary resource with the auth headers (for <img>/canvas or downloads). */
  async blob(path) {
    const res = await this.request("GET", path, { raw: true, timeoutMs: 30000 });
    return res.blob();
  }

  wsUrl(path = "/api/telemetry") {
    const loc = window.location;
    const proto = loc.protocol === "https:" ? "wss:" : "ws:";
    const base = this.base || `${proto}//${loc.host}`;
    const wsBase = base.replace(/^http/, "ws");
    return `${wsBase}${path}?token=${encodeURIComponent(this.token || "")}`;
  }
}

/**
 * Telemetry socket with bounded exponential reconnect. Calls onTick(msg) for every
 * message; onStatus({connected, attempts, lastError}) when the link changes.
 */
export class Telemetry {
  constructor(api, { onMessage, onStatus } = {}) {
    this.api = api;
    this.onMessage = onMessage || (() => {});
    this.onStatus = onStatus || (() => {});
    this.ws = null;
    this.attempts = 0;
    this.closed = false;
    this.lastMessageAt = 0;
    this.connected = false;
  }

  start() {
    this.closed = false;
    this.connect();
  }

  connect() {
    if (this.closed) return;
    let ws;
    try {
      ws = new WebSocket(this.api.wsUrl());
    } catch (e) {
      this.schedule(String(e));
      return;
    }
    this.ws = ws;
    ws.onopen = () => {
      this.attempts = 0;
      this.connected = true;
      this.onStatus({ connected: true, attempts: 0 });
    };
    ws.onmessage = (ev) => {
      this.lastMessageAt = performance.now();
      let msg;
      try { msg = JSON.parse(ev.data); } catch { return; }
      if (msg && msg.type === "hello") this.api.streamId = msg.stream_id || null;
      this.onMessage(msg);
    };
    ws.onclose = (ev) => {
      this.connected = false;
      if (this.ws === ws) this.ws = null;
      this.schedule(ev.reason || `closed (code ${ev.code})`, ev.code);
    };
    ws.onerror = () => { /* onclose follows */ };
  }

  schedule(reason, code) {
    this.onStatus({ connected: false, attempts: this.attempts, lastError: reason, code });
    if (this.closed) return;
    const delay = Math.min(5000, 250 * 2 ** Math.min(this.attempts, 5));
    this.attempts += 1;
    clearTimeout(this.retryTimer);
    this.retryTimer = setTimeout(() => this.connect(), delay);
  }

  /** The server is back (REST answered): reconnect now instead of at the end of the back-off. */
  reconnectNow() {
    if (this.closed || this.ws) return;
    clearTimeout(this.retryTimer);
    this.attempts = 0;
    this.connect();
  }

  send(obj) {
    if (this.ws && this.ws.readyState === WebSocket.OPEN) {
      this.ws.send(JSON.stringify(obj));
      return true;
    }
    return false;
  }

  stop() {
    this.closed = true;
    clearTimeout(this.retryTimer);
    if (this.ws) this.ws.close();
  }
}
