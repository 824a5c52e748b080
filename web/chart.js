// Time-series strip chart on a plain <canvas>: fixed-size ring buffer (no allocation per
// sample), drawn at most once per animation frame and only when new data arrived, so a
// fast loop or a hidden tab never builds up lag.

export class Ring {
  constructor(capacity, nSeries) {
    this.capacity = capacity;
    this.t = new Float64Array(capacity);
    this.v = Array.from({ length: nSeries }, () => new Float64Array(capacity));
    this.start = 0;
    this.length = 0;
  }
  push(t, values) {
    const i = (this.start + this.length) % this.capacity;
    this.t[i] = t;
    for (let k = 0; k < this.v.length; k++) this.v[k][i] = values[k] ?? NaN;
    if (this.length < this.capacity) this.length++;
    else this.start = (this.start + 1) % this.capacity;
  }
  clear() { this.start = 0; this.length = 0; }
  idx(j) { return (this.start + j) % this.capacity; }
  lastT() { return this.length ? this.t[this.idx(this.length - 1)] : NaN; }
  last(k) { return this.length ? this.v[k][this.idx(this.length - 1)] : NaN; }
}

const scheduled = new Set();
let rafPending = false;
function frame() {
  rafPending = false;
  const charts = Array.from(scheduled);
  scheduled.clear();
  for (const c of charts) c.draw();
}
function requestDraw(chart) {
  scheduled.add(chart);
  if (!rafPending) {
    rafPending = true;
    requestAnimationFrame(frame);
  }
}

export class StripChart {
  /**
   * @param canvas   <canvas> element (its CSS size is used; redrawn at devicePixelRatio)
   * @param opts     {windowS, series:[{label,color}], band:{lo,hi,label}, unit, yMin, yMaxMin, capacity}
   */
  constructor(canvas, opts) {
    this.canvas = canvas;
    this.o = { windowS: 30, unit: "", yMin: 0, yMaxMin: 1, capacity: 8192, ...opts };
    this.ring = new Ring(this.o.capacity, this.o.series.length);
    this.samples = 0; // total pushed (tests read it through data-samples)
    this.drawn = 0;
    this.onResize = () => requestDraw(this);
    if (typeof ResizeObserver !== "undefined") new ResizeObserver(this.onResize).observe(canvas);
    requestDraw(this);
  }

  push(t, values) {
    if (!Number.isFinite(t)) return;
    const last = this.ring.lastT();
    if (Number.isFinite(last) && t < last - 0.5) this.ring.clear(); // new session/replay seek
    if (Number.isFinite(last) && t <= last) return; // duplicate or reordered sample: drop
    this.ring.push(t, values);
    this.samples++;
    requestDraw(this);
  }

  clear() {
    this.ring.clear();
    requestDraw(this);
  }

  draw() {
    const c = this.canvas;
    const dpr = window.devicePixelRatio || 1;
    const w = Math.max(50, c.clientWidth), h = Math.max(40, c.clientHeight);
    if (c.width !== Math.round(w * dpr) || c.height !== Math.round(h * dpr)) {
      c.width = Math.round(w * dpr);
      c.height = Math.round(h * dpr);
    }
    const g = c.getContext("2d");
    g.setTransform(dpr, 0, 0, dpr, 0, 0);
    g.clearRect(0, 0, w, h);
    const css = getComputedStyle(c);
    const ink = css.getPropertyValue("--chart-ink").trim() || "#334";
    const grid = css.getPropertyValue("--chart-grid").trim() || "#dde3ea";
    const bandFill = css.getPropertyValue("--chart-band").trim() || "rgba(46,160,110,0.12)";
    const font = "11px system-ui, sans-serif";
    const padL = 38, padR = 8, padT = 6, padB = 18;
    const pw = w - padL - padR, ph = h - padT - padB;
    const r = this.ring;
    const tEnd = r.length ? r.lastT() : 0;
    const tStart = tEnd - this.o.windowS;

    // y range: at least [yMin, yMaxMin], grown to the visible data and the band.
    let yMax = this.o.yMaxMin;
    if (this.o.band) yMax = Math.max(yMax, this.o.band.hi * 1.25);
    for (let j = 0; j < r.length; j++) {
      const i = r.idx(j);
      if (r.t[i] < tStart) continue;
      for (const s of r.v) if (Number.isFinite(s[i]) && s[i] > yMax) yMax = s[i];
    }
    yMax = niceCeil(yMax * 1.05);
    const yMin = this.o.yMin;
    const X = (t) => padL + ((t - tStart) / this.o.windowS) * pw;
    const Y = (v) => padT + ph - ((v - yMin) / (yMax - yMin)) * ph;

    g.font = font;
    g.lineWidth = 1;
    // target band
    if (this.o.band) {
      const { lo, hi } = this.o.band;
      g.fillStyle = bandFill;
      g.fillRect(padL, Y(hi), pw, Y(lo) - Y(hi));
      g.strokeStyle = css.getPropertyValue("--chart-band-edge").trim() || "rgba(46,160,110,0.6)";
      g.setLineDash([4, 3]);
      g.beginPath(); g.moveTo(padL, Y(hi) + 0.5); g.lineTo(padL + pw, Y(hi) + 0.5); g.stroke();
      g.setLineDash([]);
    }
    // grid + labels
    g.strokeStyle = grid;
    g.fillStyle = ink;
    g.textAlign = "right";
    g.textBaseline = "middle";
    const step = niceStep((yMax - yMin) / 4);
    for (let v = yMin; v <= yMax + 1e-9; v += step) {
      const y = Math.round(Y(v)) + 0.5;
      g.beginPath(); g.moveTo(padL, y); g.lineTo(padL + pw, y); g.stroke();
      g.fillText(fmt(v), padL - 4, y);
    }
    g.textAlign = "center";
    g.textBaseline = "top";
    for (let s = 0; s <= this.o.windowS; s += 5) {
      const x = Math.round(padL + pw - (s / this.o.windowS) * pw) + 0.5;
      g.beginPath(); g.moveTo(x, padT); g.lineTo(x, padT + ph); g.stroke();
      g.textAlign = s === 0 ? "right" : s === this.o.windowS ? "left" : "center";
      g.fillText(s === 0 ? "now" : `−${s} s`, s === 0 ? x + 1 : x, padT + ph + 3);
    }
    // series
    g.save();
    g.beginPath(); g.rect(padL, padT, pw, ph); g.clip();
    g.lineWidth = 1.6;
    g.lineJoin = "round";
    this.o.series.forEach((s, k) => {
      g.strokeStyle = s.color;
      g.beginPath();
      let pen = false;
      for (let j = 0; j < r.length; j++) {
        const i = r.idx(j);
        if (r.t[i] < tStart - 1) continue;
        const v = r.v[k][i];
        if (!Number.isFinite(v)) { pen = false; continue; }
        const x = X(r.t[i]), y = Y(v);
        if (pen) g.lineTo(x, y); else { g.moveTo(x, y); pen = true; }
      }
      g.stroke();
    });
    g.restore();
    g.strokeStyle = ink;
    g.strokeRect(padL + 0.5, padT + 0.5, pw, ph);
    if (!r.length) {
      g.textAlign = "center"; g.textBaseline = "middle"; g.fillStyle = ink;
      g.fillText("waiting for telemetry…", padL + pw / 2, padT + ph / 2);
    }
    this.drawn++;
    c.dataset.samples = String(this.samples);
    c.dataset.draws = String(this.drawn);
  }
}

function niceStep(raw) {
  const p = 10 ** Math.floor(Math.log10(Math.max(raw, 1e-9)));
  const m = raw / p;
  return (m <= 1 ? 1 : m <= 2 ? 2 : m <= 5 ? 5 : 10) * p;
}
function niceCeil(v) {
  const s = niceStep(v / 4);
  return Math.ceil(v / s) * s;
}
function fmt(v) {
  return Math.abs(v) >= 10 || Number.isInteger(v) ? v.toFixed(0) : v.toFixed(1);
}
