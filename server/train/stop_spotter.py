"""``uspilot train stop-spotter``: the stop spotter's network on synthesised speech with noise.

Data: data/voice/stop_phrases.json's *train* phrases and carriers, spoken by its train voices (accents x
variants of espeak-ng), and ordinary sentences: the Instruction Set's train-split requests without a
stop word, and the file's train hard negatives ("Hold your breath."). The threshold is chosen on *dev*
(dev voices, the Instruction Set's val split): the lowest that keeps false stops on dev's ordinary
sentences at or under ``max_false_stops`` (1 %, the issue's bound), since a missed stop still has the
console's and the hardware's e-stop behind it, while a spotter that pauses every few sentences would be
switched off. The
test part of the file (its own phrases, carriers, hard negatives and held-out voices) is only read by
``uspilot bench stop``.

Windows: the second of features ending 0-0.3 s after a keyword's end is a stop; windows of ordinary
sentences (every 0.2 s) and the part of a stop clip before its keyword are not.
"""

from __future__ import annotations

import random
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from server.project_paths import resolve_project_path
from server.train.stop_clips import Clip, Synth, is_ordinary, make_clips, phrases, voices
from server.voice.audio import SAMPLE_RATE
from server.voice.features import FRAME_RATE, HOP, WINDOW, log_mel
from server.voice.lm import instruction_rows
from server.voice.stop_spotter import CONTEXT_FRAMES, HOP_S, SHIPPED, SpotterCheckpoint, StopNet, normalise

#: Ends of positive windows after the keyword's end (s), and the spacing of ordinary windows (s). Known
#: weakness of the shipped checkpoint, trained so: its output jumps (0.37 to 1.0) between windows 50 ms
#: apart, so two decisions in a row rarely agree; offsets drawn at random are the next thing to try.
POSITIVE_ENDS_S = (0.02, 0.1, 0.2, 0.3)
ORDINARY_EVERY_S = 0.1
#: Decisions in a row the shipped spotter needs. On dev at 1 % false stops recall was 0.58 with 1 or 2 and
#: 0.56 with 3; with 2 the jumpy output (above) missed clean words the network had scored 1.0, so 1.
CONFIRM = 1


def end_frame(t_s: float) -> int:
    """The exclusive frame index of a window whose audio ends at ``t_s``."""
    return max(0, int((t_s * SAMPLE_RATE - WINDOW) // HOP) + 1)


def windows(clip: Clip) -> tuple[list[np.ndarray], list[float]]:
    feats = log_mel(clip.samples)
    xs, ys = [], []

    def take(t_s: float, label: float) -> None:
        e = end_frame(t_s)
        if CONTEXT_FRAMES <= e <= len(feats):
            xs.append(normalise(feats[e - CONTEXT_FRAMES:e]))
            ys.append(label)

    if clip.keyword_end_s is None:
        t = CONTEXT_FRAMES / FRAME_RATE
        while t <= len(clip.samples) / SAMPLE_RATE:
            take(t, 0.0)
            t += ORDINARY_EVERY_S
    else:
        for dt in POSITIVE_ENDS_S:
            take(clip.keyword_end_s + dt, 1.0)
        take((clip.keyword_start_s or 0.0) + 0.03, 0.0)
    return xs, ys


def ordinary_sentences(data_dir: Path | None, splits: tuple[str, ...], extra: list[str]) -> list[str]:
    """The Instruction Set's requests of ``splits`` that hold no stop word, and ``extra``."""
    rows = instruction_rows(data_dir or resolve_project_path(Path("data")), splits)
    return sorted({r["instruction"] for r in rows if is_ordinary(r["instruction"])}) + list(extra)


def decisions(net: StopNet, samples: np.ndarray) -> tuple[list[int], np.ndarray, np.ndarray]:
    """The spotter's decisions over a whole clip at once (what streaming it would give): the end frame of
    each window, the windows, and the stop probability of each. Call under ``torch.inference_mode``."""
    feats = log_mel(samples)
    ends = list(range(CONTEXT_FRAMES, len(feats) + 1, round(HOP_S * FRAME_RATE)))
    if not ends:
        return [], np.zeros((0, CONTEXT_FRAMES, feats.shape[1]), np.float32), np.zeros(0, np.float32)
    x = np.stack([normalise(feats[e - CONTEXT_FRAMES:e]) for e in ends])
    return ends, x, torch.sigmoid(net(torch.from_numpy(x))).numpy()


def clip_scores(net: StopNet, clips: list[Clip], confirm: int = CONFIRM) -> list[tuple[float, float]]:
    """Per clip: (highest stop probability from the keyword's start on, highest before it); for an
    ordinary clip the first is over the whole clip and the second is 0."""
    out = []
    net.eval()
    with torch.inference_mode():
        for clip in clips:
            ends, _x, p = decisions(net, clip.samples)
            if not ends:
                out.append((0.0, 0.0))
                continue
            if confirm > 1 and len(p) >= confirm:  # the spotter fires on ``confirm`` decisions in a row
                p = np.min(np.lib.stride_tricks.sliding_window_view(p, confirm), axis=1)
                ends = ends[confirm - 1:]
            t_end = np.array([((e - 1) * HOP + WINDOW) / SAMPLE_RATE for e in ends])
            if clip.keyword_start_s is None:
                out.append((float(p.max()), 0.0))
            else:
                after = p[t_end >= clip.keyword_start_s]
                before = p[t_end < clip.keyword_start_s]
                out.append((float(after.max()) if after.size else 0.0, float(before.max()) if before.size else 0.0))
    return out


def choose_threshold(scores: list[tuple[float, float]], clips: list[Clip], max_false_stops: float) -> dict[str, Any]:
    """The lowest threshold whose false stops (an ordinary clip, or a stop clip before its keyword) stay
    at or under ``max_false_stops`` on these clips, with the recall it keeps."""
    stop = [s for s, c in zip(scores, clips, strict=True) if c.keyword_end_s is not None]
    false_scores = sorted([s[0] for s, c in zip(scores, clips, strict=True) if c.keyword_end_s is None]
                          + [b for _a, b in stop], reverse=True)
    allowed = int(max_false_stops * len(false_scores))
    above = false_scores[allowed] if allowed < len(false_scores) else 0.0  # must be strictly exceeded
    threshold = float(min(0.99999, np.nextafter(np.float32(above), np.float32(1.0))))
    fa = sum(f >= threshold for f in false_scores) / max(1, len(false_scores))
    recall = sum(a >= threshold for a, _b in stop) / max(1, len(stop))
    return {"threshold": round(threshold, 6), "recall": round(recall, 4), "false_stops": round(fa, 4)}


def mine_hard_negatives(net: StopNet, clips: list[Clip], floor: float = 0.3) -> list[np.ndarray]:
    """Windows of ordinary training clips (at the spotter's decisions) the network calls a stop above ``floor``."""
    out: list[np.ndarray] = []
    net.eval()
    with torch.inference_mode():
        for clip in clips:
            if clip.keyword_end_s is None:
                _ends, x, p = decisions(net, clip.samples)
                out.extend(x[p >= floor])
    return out


def train_stop_spotter(data_dir: Path | None = None, *, seed: int = 0, n_stop: int = 1500, n_ordinary: int = 1500,
                       epochs: int = 16, lr: float = 2e-3, channels: int = 64, max_false_stops: float = 0.01,
                       out: Path = SHIPPED, progress: bool = True) -> SpotterCheckpoint:
    t0 = time.perf_counter()
    torch.manual_seed(seed)
    random.seed(seed)
    spec = phrases(data_dir)
    synth = Synth()
    try:
        train_ord = ordinary_sentences(data_dir, ("train",), spec["train"]["hard_negatives"])
        dev_ord = ordinary_sentences(data_dir, ("val",), spec["train"]["hard_negatives"])
        train = make_clips(synth, spec["train"], train_ord, voices(spec, "train"), n_stop, n_ordinary, seed,
                           n_distractor=n_stop)
        dev = make_clips(synth, spec["train"], dev_ord, voices(spec, "dev"), n_stop // 4, n_ordinary // 4, seed + 1)
    finally:
        synth.close()
    xs: list[np.ndarray] = []
    ys: list[float] = []
    for clip in train:
        x, y = windows(clip)
        xs += x
        ys += y
    x_all = torch.from_numpy(np.stack(xs))
    y_all = torch.tensor(ys, dtype=torch.float32)
    if progress:
        print(f"{len(train)} train clips -> {len(ys)} windows ({int(y_all.sum())} stop); {len(dev)} dev clips; "
              f"synthesis {time.perf_counter() - t0:.0f} s", flush=True)
    net = StopNet(channels)
    pos_weight = torch.tensor((len(ys) - y_all.sum().item()) / max(1.0, y_all.sum().item()))
    loss_fn = nn.BCEWithLogitsLoss(pos_weight=pos_weight)
    opt = torch.optim.AdamW(net.parameters(), lr=lr, weight_decay=1e-3)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=epochs)  # per epoch: mining grows the data
    gen = torch.Generator().manual_seed(seed)
    for epoch in range(epochs):
        if epoch == epochs // 2:  # half way: the ordinary windows it still calls stops join the data
            hard = mine_hard_negatives(net, train)
            if hard:
                x_all = torch.cat([x_all, torch.from_numpy(np.stack(hard))])
                y_all = torch.cat([y_all, torch.zeros(len(hard))])
                ys = ys + [0.0] * len(hard)
            if progress:
                print(f"mined {len(hard)} hard negative windows", flush=True)
        net.train()
        order = torch.randperm(len(ys), generator=gen)
        total = 0.0
        for i in range(0, len(ys), 128):
            idx = order[i:i + 128]
            xb = x_all[idx]
            # Light SpecAugment: one band of 0-5 mels masked, so one formant does not decide alone.
            f0 = int(torch.randint(0, 36, (1,), generator=gen))
            xb = xb.clone()
            xb[:, :, f0:f0 + int(torch.randint(0, 6, (1,), generator=gen))] = 0.0
            loss = loss_fn(net(xb), y_all[idx])
            opt.zero_grad()
            loss.backward()
            opt.step()
            total += loss.item() * len(idx)
        sched.step()
        if progress:
            print(f"epoch {epoch + 1}/{epochs}: loss {total / len(ys):.4f}", flush=True)
    chosen = choose_threshold(clip_scores(net, dev, CONFIRM), dev, max_false_stops)
    metrics = {"dev": chosen, "train_windows": len(ys), "train_clips": len(train), "dev_clips": len(dev),
               "seed": seed, "epochs": epochs, "max_false_stops": max_false_stops,
               "train_s": round(time.perf_counter() - t0, 1)}
    ckpt = SpotterCheckpoint({k: v.detach().clone() for k, v in net.state_dict().items()}, chosen["threshold"],
                             channels, metrics, CONFIRM)
    ckpt.save(out)
    return ckpt
