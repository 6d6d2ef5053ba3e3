// The live force plot: pressing force and its set-point against robot time, labelled in wall-clock time
// (what a person at the bedside reads), on a canvas redrawn every animation frame. Samples arrive a few times a second in bunches (50 Hz of robot time); the time axis
// advances smoothly between bunches by following the wall clock, never ahead of the newest sample by
// more than LEAD_S, so the trace scrolls instead of jumping.

const WINDOW_S = 12;     // seconds of robot time on screen
const LEAD_S = 0.5;      // how far the axis may run ahead of the newest sample
const MAX_POINTS = 4000; // kept in memory (80 s at 50 Hz)
const OFFSET_BATCHES = 20; // wall minus robot time: the smallest of the last few batches (the least delayed)
const TICK_S = 3;        // seconds between time labels

export class ForcePlot {
  constructor(canvas, { onFps } = {}) {
    this.canvas = canvas;
    this.ctx = canvas.getContext("2d");
    this.points = [];    // [t, force, setpoint]
    this.offsets = [];   // wall-clock seconds minus robot seconds, one per batch
    this.lastT = null;   // newest sample's robot time
    this.lastWall = 0;   // wall clock (ms) when it arrived
    this.frames = 0;
    this.fpsStart = performance.now();
    this.fps = 0;
    this.onFps = onFps;
    this.running = true;
    const loop = (now) => { if (!this.running) return; this.draw(now); requestAnimationFrame(loop); };
    requestAnimationFrame(loop);
  }

  reset() { this.points = []; this.lastT = null; this.offsets = []; }

  /** Append samples ([t, force_n, setpoint_n], oldest first). */
  add(samples) {
    for (const s of samples) {
      if (this.points.length && s[0] < this.points[this.points.length - 1][0]) continue; // out of order
      this.points.push(s);
    }
    if (this.points.length > MAX_POINTS) this.points.splice(0, this.points.length - MAX_POINTS);
    if (this.points.length) {
      this.lastT = this.points[this.points.length - 1][0];
      this.lastWall = performance.now();
      this.offsets.push(Date.now() / 1000 - this.lastT);
      if (this.offsets.length > OFFSET_BATCHES) this.offsets.shift();
    }
  }

  /** The right edge of the time axis now. */
  axisEnd(now) {
    if (this.lastT === null) return WINDOW_S;
    return this.lastT + Math.min(LEAD_S, Math.max(0, (now - this.lastWall) / 1000));
  }

  draw(now) {
    const { canvas, ctx } = this;
    const dpr = window.devicePixelRatio || 1;
    const w = canvas.clientWidth || canvas.width, h = canvas.clientHeight || canvas.height;
    if (canvas.width !== Math.round(w * dpr)) { canvas.width = Math.round(w * dpr); canvas.height = Math.round(h * dpr); }
    ctx.setTransform(dpr, 0, 0, dpr, 0, 0);
    ctx.clearRect(0, 0, w, h);
    const left = 36, right = 8, top = 8, bottom = 20;
    const t1 = this.axisEnd(now), t0 = t1 - WINDOW_S;
    const visible = this.points.filter((p) => p[0] >= t0 - 0.1);
    const fmax = Math.max(8, ...visible.map((p) => Math.max(p[1], p[2]))) * 1.15;
    const fmin = Math.min(0, ...visible.map((p) => p[1]));
    const x = (t) => left + ((t - t0) / WINDOW_S) * (w - left - right);
    const y = (f) => top + (1 - (f - fmin) / (fmax - fmin)) * (h - top - bottom);
    ctx.strokeStyle = "#30363d"; ctx.fillStyle = "#8b949e"; ctx.lineWidth = 1; ctx.font = "13px system-ui";
    for (let f = 0; f <= fmax; f += fmax > 16 ? 5 : 2) {
      ctx.beginPath(); ctx.moveTo(left, y(f)); ctx.lineTo(w - right, y(f)); ctx.stroke();
      ctx.fillText(`${f}`, 6, y(f) + 4);
    }
    const offset = this.offsets.length ? Math.min(...this.offsets) : null;
    for (let t = Math.ceil(t0 / TICK_S) * TICK_S; t <= t1; t += TICK_S) {
      const label = offset === null ? `${t}s` : new Date((t + offset) * 1000).toLocaleTimeString([], { hour12: false });
      ctx.fillText(label, x(t) - (offset === null ? 8 : 26), h - 5);
    }
    const line = (idx, colour, width, dash) => {
      ctx.strokeStyle = colour; ctx.lineWidth = width; ctx.setLineDash(dash); ctx.beginPath();
      visible.forEach((p, i) => (i ? ctx.lineTo(x(p[0]), y(p[idx])) : ctx.moveTo(x(p[0]), y(p[idx]))));
      ctx.stroke(); ctx.setLineDash([]);
    };
    line(2, "#d29922", 1.5, [6, 4]);
    line(1, "#58a6ff", 2, []);
    ctx.fillStyle = "#58a6ff"; ctx.fillText("force", w - 110, 18);
    ctx.fillStyle = "#d29922"; ctx.fillText("set-point", w - 70, 18);
    this.frames += 1;
    if (now - this.fpsStart >= 1000) {
      this.fps = (this.frames * 1000) / (now - this.fpsStart);
      this.frames = 0; this.fpsStart = now;
      if (this.onFps) this.onFps(this.fps);
    }
  }
}
