// Server refusals in the operator's words. The server's own text is kept (after "—") so nothing
// is hidden; a known refusal gets a first sentence that says what happened and what to do, with
// units. Unknown messages pass through unchanged.

const MP = (px) => `${(px / 1e6).toFixed(px >= 1e7 ? 0 : 1)} megapixels`;
const MB = (b) => `${(b / 1e6).toFixed(b >= 1e7 ? 0 : 1)} MB`;

const RULES = [
  // "PNG image is 8000x8000 px, limit is 40.0 Mpx (...)" / "image decoded to WxH px, limit is 40.0 Mpx"
  [/image (?:is|decoded to) (\d+)x(\d+) px, limit is ([\d.]+) Mpx/i, (m) =>
    `This image is ${m[1]} × ${m[2]} px (${MP(m[1] * m[2])}); the console takes at most ${MP(Number(m[3]) * 1e6)}. ` +
    "Scale it down (for example to 1920 × 1080) and load it again."],
  // "image is 52.4 MB (52428800 bytes), limit is 40.0 MB"
  [/image is [\d.]+ MB \((\d+) bytes\), limit is ([\d.]+) MB/i, (m) =>
    `This file is ${MB(Number(m[1]))}; the console takes images up to ${MB(Number(m[2]) * 1e6)}. Save it as JPEG or scale it down.`],
  [/(?:413|too large|payload too large|body .*exceeds)/i, () =>
    "The file is larger than the console accepts. Save it as JPEG or scale it down, then load it again."],
  [/suction\/calibration/i, () =>
    "This image is not calibrated, so the console cannot turn its pixels into tip positions. Choose " +
    "\"calibrate\", jog the tip onto a visible spot and click where it stands (at least 4 well-spread spots), " +
    "or load a saved calibration; then start suction."],
  [/(?:cannot|could not) (?:decode|read)|not a readable image|not an image|unsupported image/i, () =>
    "The console could not read this file as an image. Choose a PNG or JPEG endoscope frame."],
  [/lease|held by/i, () => null], // already in plain words (who holds control)
];

/** The text to show for an error message from the server (``err`` may carry status/kind). */
export function operatorText(text, err = null) {
  const t = String(text || "");
  for (const [re, fn] of RULES) {
    const m = t.match(re);
    if (!m) continue;
    const human = fn(m);
    return human ? `${human} — ${t}` : t;
  }
  if (err && err.status === 0) return `${t}. Is \`vertip serve\` still running? The page retries on its own.`;
  return t;
}

/** Operator words for a file the page refuses before sending it (type and size checks). */
export function checkImageFile(file, { maxBytes, maxPixels, width, height }) {
  if (file.type && !/^image\/(png|jpeg)$/.test(file.type)) {
    return `"${file.name}" is ${file.type}; choose a PNG or JPEG endoscope image.`;
  }
  if (Number.isFinite(maxBytes) && file.size > maxBytes) {
    return `"${file.name}" is ${MB(file.size)}; the console takes images up to ${MB(maxBytes)}. Save it as JPEG or scale it down.`;
  }
  if (Number.isFinite(width) && Number.isFinite(height) && Number.isFinite(maxPixels) && width * height > maxPixels) {
    return `"${file.name}" is ${width} × ${height} px (${MP(width * height)}); the console takes at most ${MP(maxPixels)}. ` +
      "Scale it down (for example to 1920 × 1080) and load it again.";
  }
  return null;
}
