"""``uspilot bench stop``: the stop spotter on held-out voices, phrases and carriers, with noise.

Clean evaluation set: data/voice/stop_phrases.json's *test* part (its phrases, pre- and post-carriers and
hard negatives, written before training) spoken by its *test* voices (accents and variants no training
or threshold choice heard), and the Instruction Set's *test*-split requests that hold no stop word. Every
clip is streamed through :class:`~server.voice.stop_spotter.StopSpotter` in 20 ms blocks, as a
microphone delivers it. A stop clip counts as stopped when the spotter fires at or after the keyword's
start; firing before it (on the carrier) is a false stop. Latency is the end of the audio the firing
decision saw minus the end of the keyword, plus that decision's compute time: what a patient would wait
after the word before the interrupt is sent. Figures by noise, with the CPU.
"""

from __future__ import annotations

import platform
import time
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np
import torch

from server.train.stop_clips import NOISES, Clip, Synth, make_clips, phrases, voices
from server.train.stop_spotter import ordinary_sentences
from server.voice.audio import SAMPLE_RATE
from server.voice.stop_spotter import SHIPPED, StopSpotter

#: Block size a microphone delivers (s).
BLOCK_S = 0.02


def cpu_name() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def stream(spotter: StopSpotter, clip: Clip) -> tuple[float | None, float]:
    """(the time the spotter fired, None if never; that decision's compute seconds)."""
    spotter.reset()
    step = int(BLOCK_S * SAMPLE_RATE)
    for i in range(0, len(clip.samples), step):
        heard = spotter.feed(clip.samples[i:i + step])
        if heard is not None:
            return heard.t_s, heard.compute_s
    return None, 0.0


def _pct(values: list[float], q: float) -> float | None:
    return round(float(np.percentile(values, q)), 3) if values else None


def run_stop_bench(*, n_stop: int = 600, n_ordinary: int = 400, seed: int = 11, checkpoint: Path = SHIPPED,
                   threshold: float | None = None, data_dir: Path | None = None, progress: bool = True
                   ) -> dict[str, Any]:
    spec = phrases(data_dir)
    spotter = StopSpotter.load(checkpoint, **({} if threshold is None else {"threshold": threshold}))
    synth = Synth()
    t0 = time.perf_counter()
    try:
        ordinary = ordinary_sentences(data_dir, ("test",), spec["test"]["hard_negatives"])
        clips = make_clips(synth, spec["test"], ordinary, voices(spec, "test"), n_stop, n_ordinary, seed)
        hard = set(spec["test"]["hard_negatives"])
        # Every hard negative at least once per noise kind: they are the sentences most like a stop.
        clips += make_clips(synth, {"phrases": [], "pre": [], "post": []}, sorted(hard), voices(spec, "test"), 0,
                            len(hard) * 3, seed + 1)
    finally:
        synth.close()
    if progress:
        print(f"{len(clips)} test clips synthesised in {time.perf_counter() - t0:.0f} s; streaming …", flush=True)
    by_noise: dict[str, list[bool]] = defaultdict(list)
    latencies: list[float] = []
    computes: list[float] = []
    stopped = early = false_ordinary = false_hard = n_hard = 0
    missed: list[str] = []
    fired_on: list[str] = []
    for clip in clips:
        fired, compute = stream(spotter, clip)
        if compute:
            computes.append(compute)
        if clip.keyword_end_s is None:
            is_hard = clip.text in hard
            n_hard += is_hard
            if fired is not None:
                false_ordinary += 1
                false_hard += is_hard
                fired_on.append(clip.text)
            continue
        hit = fired is not None and fired >= (clip.keyword_start_s or 0.0)
        if fired is not None and not hit:
            early += 1
        stopped += hit
        by_noise[clip.noise].append(hit)
        if hit:
            latencies.append(fired - (clip.keyword_end_s or 0.0) + compute)
        else:
            missed.append(f"{clip.text!r} ({clip.voice}, {clip.noise})")
    n_stop_clips = sum(c.keyword_end_s is not None for c in clips)
    n_ord = len(clips) - n_stop_clips
    return {
        "cpu": cpu_name(), "torch_capability": torch.backends.cpu.get_cpu_capability(),
        "torch_threads": torch.get_num_threads(), "threshold": spotter.threshold,
        "stop_clips": n_stop_clips, "ordinary_clips": n_ord, "hard_negative_clips": n_hard,
        "stopped": round(stopped / max(1, n_stop_clips), 4),
        "stopped_by_noise": {k: round(float(np.mean(v)), 4) for k, v in sorted(by_noise.items())},
        "fired_before_the_keyword": early,
        "false_stops_ordinary": round(false_ordinary / max(1, n_ord), 4),
        "false_stops_hard_negatives": round(false_hard / max(1, n_hard), 4),
        "latency_s": {"p50": _pct(latencies, 50), "p95": _pct(latencies, 95), "max": _pct(latencies, 100)},
        "decision_compute_ms": {"p50": _pct([c * 1e3 for c in computes], 50),
                                "p95": _pct([c * 1e3 for c in computes], 95)},
        "missed": missed[:20], "fired_on": sorted(set(fired_on))[:20],
        "noises": [f"{k}:{v}" for k, v in NOISES], "voices": voices(spec, "test"), "seed": seed,
    }
