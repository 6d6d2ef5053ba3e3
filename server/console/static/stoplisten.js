// The always-on spoken stop: while on, the microphone streams to the server's stop spotter
// (WebSocket /voice/stop-listen, int16 mono 16 kHz PCM in 20-50 ms messages), which interrupts the robot
// the moment it hears "stop", "wait", "hold on", "ouch", "that hurts", "too hard" or "emergency" —
// without the transcript, the router or a confirmation (docs/console.md). The request microphone beside
// it is unchanged: that one records a request to read and plan.

import { auth } from "./api.js";

const RATE = 16000;
const KEY = "uspilot.stoplisten";

export class StopListener {
  constructor(button, { robot, onStop, onError, onState }) {
    Object.assign(this, { button, robot, onStop, onError, onState });
    this.live = null;
    button.addEventListener("click", () => (this.live ? this.stop() : this.start()));
  }

  /** On again after a reload when it was on (the browser may still ask for the microphone). */
  resume() { if (sessionStorage.getItem(KEY) === "on" && !this.live) this.start(); }

  async start() {
    if (!navigator.mediaDevices?.getUserMedia) {
      this.onError("No microphone is available to this page (it needs https or localhost, and a microphone).");
      return;
    }
    const scheme = location.protocol === "https:" ? "wss" : "ws";
    const url = `${scheme}://${location.host}/voice/stop-listen?robot_id=${encodeURIComponent(this.robot())}`
      + `&access_token=${encodeURIComponent(auth.token || "")}`;
    try {
      const stream = await navigator.mediaDevices.getUserMedia({ audio: { channelCount: 1, echoCancellation: false,
        noiseSuppression: false, autoGainControl: true } });
      const ws = new WebSocket(url);
      ws.binaryType = "arraybuffer";
      const ctx = new AudioContext({ sampleRate: RATE });
      const source = ctx.createMediaStreamSource(stream);
      const node = ctx.createScriptProcessor(512, 1, 1);  // 32 ms blocks at 16 kHz
      node.onaudioprocess = (e) => {
        if (ws.readyState !== WebSocket.OPEN) return;
        const x = e.inputBuffer.getChannelData(0);
        const pcm = new Int16Array(x.length);
        for (let i = 0; i < x.length; i++) pcm[i] = Math.max(-1, Math.min(1, x[i])) * 0x7fff;
        ws.send(pcm.buffer);
      };
      ws.onmessage = (m) => {
        const msg = JSON.parse(m.data);
        if (msg.stopped) this.onStop(msg);
        else if (msg.error) this.onError(`Spoken stop: ${msg.error}`);
        else if (msg.listening) this.setState("listening");
      };
      ws.onclose = () => { if (this.live && this.live.ws === ws) { this.teardown(); this.setState("off"); } };
      source.connect(node); node.connect(ctx.destination);
      this.live = { stream, ctx, node, ws };
      sessionStorage.setItem(KEY, "on");
      this.setState("connecting");
    } catch (err) {
      this.onError(`The microphone could not be opened for the spoken stop: ${err.message || err}`);
    }
  }

  stop() {
    sessionStorage.setItem(KEY, "off");
    this.teardown();
    this.setState("off");
  }

  teardown() {
    if (!this.live) return;
    const { stream, ctx, node, ws } = this.live;
    this.live = null;
    node.disconnect(); stream.getTracks().forEach((t) => t.stop()); ctx.close();
    if (ws.readyState <= WebSocket.OPEN) ws.close();
  }

  setState(st) {
    this.button.dataset.state = st;
    this.button.setAttribute("aria-pressed", String(st !== "off"));
    this.button.textContent = st === "off" ? "Spoken stop: off" : st === "listening" ? "Spoken stop: listening" : "Spoken stop: …";
    this.onState(st);
  }
}
