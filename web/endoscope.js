// Endoscope image canvas: shows the image (or the server's segmentation overlay), and
// turns clicks into image pixels for the three interactions: pick a region (seed click),
// draw a polygon, and mark calibration points. Draws the planned zig-zag path on top.

export class EndoscopeView {
  constructor(canvas, { onSeed, onPolygon, onCalibPoint, onHover } = {}) {
    this.canvas = canvas;
    this.cb = { onSeed, onPolygon, onCalibPoint, onHover };
    this.image = null;      // ImageBitmap of the plain image
    this.overlay = null;    // ImageBitmap of the server overlay (mask + path), optional
    this.showOverlay = true;
    this.size = null;       // [width, height] of the image in pixels
    this.mode = "seed";     // "seed" | "polygon" | "calibrate"
    this.seed = null;
    this.polygon = [];
    this.polygonClosed = false;
    this.calib = [];        // [{px:[u,v], rcm:[x,y,z]}]
    this.path = null;       // [[u,v], ...]
    this.tipPx = null;      // projected live tip, when calibrated
    this.hover = null;
    this.enabled = true;
    canvas.addEventListener("click", (e) => this.click(e));
    canvas.addEventListener("dblclick", (e) => { e.preventDefault(); this.closePolygon(); });
    canvas.addEventListener("mousemove", (e) => {
      this.hover = this.toImage(e);
      if (this.cb.onHover) this.cb.onHover(this.hover);
      this.redraw();
    });
    canvas.addEventListener("mouseleave", () => { this.hover = null; this.redraw(); });
    if (typeof ResizeObserver !== "undefined") new ResizeObserver(() => this.redraw()).observe(canvas);
    this.pending = false;
    this.redraw();
  }

  setImage(bitmap, size) {
    this.image = bitmap;
    this.overlay = null;
    this.size = size || [bitmap.width, bitmap.height];
    this.seed = null;
    this.polygon = [];
    this.polygonClosed = false;
    this.path = null;
    this.calib = [];
    this.redraw();
  }
  /** No image (e.g. after a failed upload): the empty-canvas hint again. */
  clear() {
    this.image = null; this.overlay = null; this.size = null; this.seed = null;
    this.polygon = []; this.polygonClosed = false; this.path = null; this.calib = []; this.tipPx = null;
    this.redraw();
  }
  setOverlay(bitmap) { this.overlay = bitmap; this.redraw(); }
  setPath(pathPx) { this.path = pathPx; this.redraw(); }
  setMode(mode) {
    this.mode = mode;
    if (mode === "polygon") { this.polygon = []; this.polygonClosed = false; }
    this.canvas.dataset.mode = mode;
    this.redraw();
  }
  clearPolygon() { this.polygon = []; this.polygonClosed = false; this.redraw(); }

  /** Fit rectangle of the image inside the canvas (CSS pixels). */
  layout() {
    const w = this.canvas.clientWidth, h = this.canvas.clientHeight;
    if (!this.size) return { x: 0, y: 0, s: 1, w, h };
    const [iw, ih] = this.size;
    const s = Math.min(w / iw, h / ih);
    return { x: (w - iw * s) / 2, y: (h - ih * s) / 2, s, w, h };
  }

  toImage(e) {
    if (!this.size) return null;
    const r = this.canvas.getBoundingClientRect();
    const L = this.layout();
    const u = (e.clientX - r.left - L.x) / L.s, v = (e.clientY - r.top - L.y) / L.s;
    if (u < 0 || v < 0 || u >= this.size[0] || v >= this.size[1]) return null;
    return [Math.round(u * 10) / 10, Math.round(v * 10) / 10];
  }

  click(e) {
    if (!this.enabled) return;
    const p = this.toImage(e);
    if (!p) return;
    if (this.mode === "seed") {
      this.seed = p;
      if (this.cb.onSeed) this.cb.onSeed(p);
    } else if (this.mode === "polygon") {
      if (this.polygonClosed) { this.polygon = []; this.polygonClosed = false; }
      const L = this.layout();
      if (this.polygon.length >= 3) {
        const [u0, v0] = this.polygon[0];
        if (Math.hypot((p[0] - u0) * L.s, (p[1] - v0) * L.s) < 10) { this.closePolygon(); return; }
      }
      this.polygon.push(p);
    } else if (this.mode === "calibrate") {
      if (this.cb.onCalibPoint) this.cb.onCalibPoint(p);
    }
    this.redraw();
  }

  closePolygon() {
    if (this.mode !== "polygon" || this.polygon.length < 3 || this.polygonClosed) return;
    this.polygonClosed = true;
    if (this.cb.onPolygon) this.cb.onPolygon(this.polygon.slice());
    this.redraw();
  }

  redraw() {
    if (this.pending) return;
    this.pending = true;
    requestAnimationFrame(() => { this.pending = false; this.draw(); });
  }

  draw() {
    const c = this.canvas, dpr = window.devicePixelRatio || 1;
    const w = Math.max(10, c.clientWidth), h = Math.max(10, c.clientHeight);
    if (c.width !== Math.round(w * dpr) || c.height !== Math.round(h * dpr)) {
      c.width = Math.round(w * dpr); c.height = Math.round(h * dpr);
    }
    const g = c.getContext("2d");
    g.setTransform(dpr, 0, 0, dpr, 0, 0);
    g.fillStyle = "#1d2530";
    g.fillRect(0, 0, w, h);
    if (!this.image) {
      g.fillStyle = "#c9d3de";
      g.font = "14px system-ui, sans-serif";
      g.textAlign = "center";
      g.fillText("Drop an endoscope image here,", w / 2, h / 2 - 10);
      g.fillText("choose a file, or capture the simulated camera", w / 2, h / 2 + 12);
      return;
    }
    const L = this.layout();
    const P = ([u, v]) => [L.x + u * L.s, L.y + v * L.s];
    const img = this.showOverlay && this.overlay ? this.overlay : this.image;
    g.imageSmoothingEnabled = true;
    g.drawImage(img, L.x, L.y, this.size[0] * L.s, this.size[1] * L.s);

    // planned path: white halo + teal line, start and end marks
    if (this.path && this.path.length > 1) {
      g.lineJoin = "round";
      for (const [width, color] of [[5, "rgba(255,255,255,0.85)"], [2.2, "#0b7a75"]]) {
        g.lineWidth = width; g.strokeStyle = color;
        g.beginPath();
        this.path.forEach((q, i) => { const [x, y] = P(q); if (i) g.lineTo(x, y); else g.moveTo(x, y); });
        g.stroke();
      }
      dot(g, P(this.path[0]), 6, "#0b7a75", "S");
      dot(g, P(this.path[this.path.length - 1]), 6, "#5a6b7d", "E");
    }
    // polygon being drawn
    if (this.polygon.length) {
      g.lineWidth = 2; g.strokeStyle = "#ffd166"; g.fillStyle = "rgba(255,209,102,0.18)";
      g.beginPath();
      this.polygon.forEach((q, i) => { const [x, y] = P(q); if (i) g.lineTo(x, y); else g.moveTo(x, y); });
      if (this.polygonClosed) { g.closePath(); g.fill(); }
      else if (this.hover && this.mode === "polygon") { const [x, y] = P(this.hover); g.lineTo(x, y); }
      g.stroke();
      this.polygon.forEach((q) => dot(g, P(q), 3.5, "#ffd166"));
    }
    if (this.seed && this.mode === "seed") cross(g, P(this.seed), 9, "#ffd166");
    // calibration points, numbered
    this.calib.forEach((cp, i) => { cross(g, P(cp.px), 8, "#4cc9f0"); label(g, P(cp.px), String(i + 1), "#4cc9f0"); });
    if (this.tipPx) cross(g, P(this.tipPx), 7, "#ef476f");
    if (this.hover) {
      g.font = "11px system-ui, sans-serif"; g.textAlign = "left"; g.fillStyle = "rgba(0,0,0,0.55)";
      const t = `u ${this.hover[0].toFixed(0)}  v ${this.hover[1].toFixed(0)}`;
      g.fillRect(6, h - 22, g.measureText(t).width + 10, 16);
      g.fillStyle = "#fff"; g.fillText(t, 11, h - 10);
    }
  }
}

function dot(g, [x, y], r, color, text) {
  g.fillStyle = color; g.beginPath(); g.arc(x, y, r, 0, 2 * Math.PI); g.fill();
  g.strokeStyle = "#fff"; g.lineWidth = 1.5; g.stroke();
  if (text) {
    g.fillStyle = "#fff"; g.font = "bold 8px system-ui, sans-serif";
    g.textAlign = "center"; g.textBaseline = "middle"; g.fillText(text, x, y + 0.5);
    g.textBaseline = "alphabetic";
  }
}
function cross(g, [x, y], r, color) {
  g.lineWidth = 3; g.strokeStyle = "rgba(0,0,0,0.6)";
  g.beginPath(); g.moveTo(x - r, y); g.lineTo(x + r, y); g.moveTo(x, y - r); g.lineTo(x, y + r); g.stroke();
  g.lineWidth = 1.5; g.strokeStyle = color;
  g.beginPath(); g.moveTo(x - r, y); g.lineTo(x + r, y); g.moveTo(x, y - r); g.lineTo(x, y + r); g.stroke();
}
function label(g, [x, y], text, color) {
  g.font = "bold 12px system-ui, sans-serif"; g.textAlign = "left"; g.textBaseline = "bottom";
  g.lineWidth = 3; g.strokeStyle = "rgba(0,0,0,0.7)"; g.strokeText(text, x + 6, y - 4);
  g.fillStyle = color; g.fillText(text, x + 6, y - 4);
  g.textBaseline = "alphabetic";
}
