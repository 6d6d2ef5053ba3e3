// The microphone button: records a request in the browser (16 kHz mono WAV, no cloud speech service)
// and sends it to the server's offline transcriber at POST /voice/transcribe, which answers {"text": …}.

import { api, ApiError } from "./api.js";

const RATE = 16000;

function wav(chunks, rate) {
  const n = chunks.reduce((a, c) => a + c.length, 0);
  const buf = new ArrayBuffer(44 + 2 * n), v = new DataView(buf);
  const str = (o, s) => [...s].forEach((ch, i) => v.setUint8(o + i, ch.charCodeAt(0)));
  str(0, "RIFF"); v.setUint32(4, 36 + 2 * n, true); str(8, "WAVE"); str(12, "fmt ");
  v.setUint32(16, 16, true); v.setUint16(20, 1, true); v.setUint16(22, 1, true); v.setUint32(24, rate, true);
  v.setUint32(28, 2 * rate, true); v.setUint16(32, 2, true); v.setUint16(34, 16, true); str(36, "data");
  v.setUint32(40, 2 * n, true);
  let o = 44;
  for (const c of chunks) for (const s of c) { v.setInt16(o, Math.max(-1, Math.min(1, s)) * 0x7fff, true); o += 2; }
  return new Blob([buf], { type: "audio/wav" });
}

export class Mic {
  constructor(button, { onText, onError }) {
    this.button = button; this.onText = onText; this.onError = onError; this.rec = null;
    button.addEventListener("click", () => (this.rec ? this.stop() : this.start()));
  }

  async start() {
    if (!navigator.mediaDevices?.getUserMedia) {
      this.onError("No microphone is available to this page (it needs https or localhost, and a microphone).");
      return;
    }
    try {
      const stream = await navigator.mediaDevices.getUserMedia({ audio: { channelCount: 1 } });
      const ctx = new AudioContext({ sampleRate: RATE });
      const source = ctx.createMediaStreamSource(stream);
      const node = ctx.createScriptProcessor(4096, 1, 1);
      const chunks = [];
      node.onaudioprocess = (e) => chunks.push(new Float32Array(e.inputBuffer.getChannelData(0)));
      source.connect(node); node.connect(ctx.destination);
      this.rec = { stream, ctx, node, chunks };
      this.button.dataset.recording = "true";
    } catch (err) {
      this.onError(`The microphone could not be opened: ${err.message || err}`);
    }
  }

  async stop() {
    const { stream, ctx, node, chunks } = this.rec;
    this.rec = null;
    this.button.dataset.recording = "false";
    node.disconnect(); stream.getTracks().forEach((t) => t.stop());
    const rate = ctx.sampleRate;
    await ctx.close();
    try {
      const out = await api("/voice/transcribe", { method: "POST", body: wav(chunks, rate) });
      if (out && out.text) this.onText(out.text);
      else this.onError("Nothing was understood; please speak again.");
    } catch (err) {
      if (err instanceof ApiError && err.status === 404) this.onError("Voice transcription is not enabled on this server.");
      else this.onError(err.message);
    }
  }
}
