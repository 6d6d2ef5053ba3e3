// The live force plot: pressing force and its set-point against robot time, on a canvas redrawn every
// animation frame. Samples arrive a few times a second in bunches (50 Hz of robot time); the time axis
// advances smoothly between bunches by following the wall clock, never ahead of the newest sample by
// more than LEAD_S, so the trace scrolls instead of jumping.

const WINDOW_S = 12;     // seconds of robot time on screen
const LEAD_S = 0.5;      // how far the axis may run ahead of the newest sample
const MAX_POINTS = 4000; // kept in memory (80 s at 50 Hz)

export class ForcePlot {
  constructor(canvas, { onFps } = {}) {
    this.canvas = canvas;
    this.ctx = canvas.getContext("2d");
    this.points = [];    // [t, force, setpoint]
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

  reset() { this.points = []; this.lastT = null; }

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
    ctx.strokeStyle = "#30363d"; ctx.fillStyle = "#8b949e"; ctx.lineWidth = 1; ctx.font = "11px system-ui";
    for (let f = 0; f <= fmax; f += fmax > 16 ? 5 : 2) {
      ctx.beginPath(); ctx.moveTo(left, y(f)); ctx.lineTo(w - right, y(f)); ctx.stroke();
      ctx.fillText(`${f}`, 6, y(f) + 4);
    }
    for (let t = Math.ceil(t0); t <= t1; t += 2) ctx.fillText(`${t}s`, x(t) - 8, h - 5);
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
