// The live ultrasound frame: polls the session's latest JPEG (the ETag is the frame id, so an unchanged
// frame costs a 304) and draws it on a canvas with the segmentation outline on top once segment_organ
// has produced one (its result carries the outline as fractions of the image).

import { api } from "./api.js";

const POLL_MS = 100; // the agent streams ~10 frames a second

/** Draw an image and, if given, the outline [[x, y] in 0..1] with a label. */
export function drawFrame(canvas, image, outline, label) {
  const ctx = canvas.getContext("2d");
  canvas.width = image.width; canvas.height = image.height;
  ctx.drawImage(image, 0, 0);
  if (outline && outline.length > 2) {
    ctx.strokeStyle = "#3fb950"; ctx.lineWidth = Math.max(2, image.width / 160);
    ctx.fillStyle = "rgba(63, 185, 80, 0.18)";
    ctx.beginPath();
    outline.forEach(([fx, fy], i) => (i ? ctx.lineTo(fx * image.width, fy * image.height)
      : ctx.moveTo(fx * image.width, fy * image.height)));
    ctx.closePath(); ctx.fill(); ctx.stroke();
    if (label) {
      ctx.fillStyle = "#3fb950"; ctx.font = `${Math.max(12, image.width / 22)}px system-ui`;
      ctx.fillText(label, 8, image.height - 10);
    }
  }
}

export class LiveFrame {
  constructor(canvas, label) {
    this.canvas = canvas; this.label = label;
    this.sessionId = null; this.etag = null; this.timer = null;
    this.overlay = null; // {outline, organ, fromStep}
    this.count = 0;
  }

  follow(sessionId) {
    this.stop();
    this.sessionId = sessionId; this.etag = null; this.overlay = null;
    this.clear("waiting for the first frame of this session");
    const tick = async () => {
      if (this.sessionId !== sessionId) return;
      try { await this.poll(sessionId); } catch { /* a missed frame is shown by the next one */ }
      if (this.sessionId === sessionId) this.timer = setTimeout(tick, POLL_MS);
    };
    tick();
  }

  stop() { clearTimeout(this.timer); this.timer = null; this.sessionId = null; }

  /** A blank image, so a new session never shows the last session's frame as its own. */
  clear(text) {
    const ctx = this.canvas.getContext("2d");
    ctx.fillStyle = "#000"; ctx.fillRect(0, 0, this.canvas.width, this.canvas.height);
    this.canvas.dataset.overlay = "false";
    this.label.textContent = text;
  }

  /** The session ended: one last look (the segmented key frame comes at the very end), then stop. */
  async finish() {
    const id = this.sessionId;
    this.stop();
    if (id) { try { await this.poll(id); } catch { /* nothing newer */ } }
  }

  setOverlay(outline, organ, fromStep) { this.overlay = { outline, organ, fromStep }; }

  async poll(sessionId) {
    const headers = this.etag ? { "If-None-Match": this.etag } : {};
    const resp = await api(`/sessions/${sessionId}/frame`, { headers, raw: true });
    if (resp.status !== 200) return;
    this.etag = resp.headers.get("ETag");
    const step = Number(resp.headers.get("X-Step-Index") || -1);
    const image = await createImageBitmap(await resp.blob());
    const ov = this.overlay && step >= this.overlay.fromStep ? this.overlay : null;
    drawFrame(this.canvas, image, ov && ov.outline, ov && ov.organ);
    this.count += 1;
    this.canvas.dataset.frames = String(this.count);
    this.canvas.dataset.overlay = ov ? "true" : "false";
    this.label.textContent = `live image, step ${step + 1}`;
    this.label.title = resp.headers.get("X-Frame-Id") || "";
  }
}
