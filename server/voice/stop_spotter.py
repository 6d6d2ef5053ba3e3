"""The always-on stop path: spots stop-direction words in streaming audio, beside the transcription.

Transcribing, routing and planning a spoken "stop" takes a second or more, and the recogniser may hear
it as something else ("hey doctor stop" → "hang on the gall"). The spotter does not transcribe: a small
convolutional network looks at the last second of log-mel features every ``hop_s`` and says whether it
ends in one of the stop words (stop, wait, hold on, ouch, that hurts, too hard, emergency). A hit is an
``interrupt`` (the probe holds; reversible, unlike an e-stop), sent without the transcript, the router or
a confirmation. Trained by ``uspilot train stop-spotter`` on espeak-ng speech with noise; measured by
``uspilot bench stop`` on held-out voices (docs/voice.md).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn

from server.voice.audio import SAMPLE_RATE
from server.voice.features import FRAME_RATE, HOP, N_MELS, WINDOW, log_mel

SHIPPED = Path(__file__).resolve().parent / "weights" / "stop_spotter.pt"
#: Time between decisions (s): the window slides this far, so a word is judged within this of its end.
HOP_S = 0.05
#: The context one decision looks at (s): the longest stop phrase ("that hurts") with room before it.
CONTEXT_S = 1.0
CONTEXT_FRAMES = int(CONTEXT_S * FRAME_RATE)


class StopNet(nn.Module):
    """(batch, frames, mels) log-mel → logit that the window ends in a stop word. Convolutions over time
    with the mel bands as channels (the TC-ResNet idea: keyword spotting needs time context more than
    2-D filters), dilated so the last output sees the whole second (a word, and what came before it:
    "hold on" against "hold your breath"); about 90k parameters, 4 M multiply-adds a window."""

    def __init__(self, channels: int = 64) -> None:
        super().__init__()
        c = channels

        def block(c_in: int, c_out: int, dilation: int) -> list[nn.Module]:
            return [nn.Conv1d(c_in, c_out, 5, padding=2 * dilation, dilation=dilation), nn.BatchNorm1d(c_out),
                    nn.ReLU()]

        self.body = nn.Sequential(
            *block(N_MELS, c, 1), nn.MaxPool1d(2),
            *block(c, c, 2), nn.MaxPool1d(2),
            *block(c, c, 2), *block(c, c + c // 2, 4),
        )
        self.head = nn.Linear(c + c // 2, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = self.body(x.transpose(1, 2))
        # The decision is about the window's end: the last quarter of the outputs (the last ~0.25 s),
        # each of which sees most of the window.
        return self.head(h[:, :, -max(1, h.shape[2] // 4):].amax(dim=2)).squeeze(-1)


def normalise(feats: np.ndarray) -> np.ndarray:
    """Per-window mean removal: the spotter should not care how loud the microphone is."""
    return feats - feats.mean()


@dataclass(frozen=True)
class SpotterCheckpoint:
    state_dict: dict
    threshold: float
    channels: int
    metrics: dict
    #: Decisions in a row (``HOP_S`` apart) that must reach the threshold: one spike is not a word.
    confirm: int = 2

    def save(self, path: Path) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        torch.save({"state_dict": self.state_dict, "threshold": self.threshold, "channels": self.channels,
                    "metrics": self.metrics, "confirm": self.confirm}, path)

    @classmethod
    def load(cls, path: Path) -> SpotterCheckpoint:
        raw = torch.load(path, map_location="cpu", weights_only=True)
        return cls(raw["state_dict"], float(raw["threshold"]), int(raw["channels"]), dict(raw["metrics"]),
                   int(raw.get("confirm", 1)))


@dataclass(frozen=True)
class StopHeard:
    """A stop word heard: when (s of audio fed so far), how sure, and how long the decision took."""

    t_s: float
    probability: float
    compute_s: float


class StopSpotter:
    """Streaming: :meth:`feed` blocks of int16 mono 16 kHz audio of any size; it answers with the stop
    heard in them, if any. After a hit it stays quiet for ``refractory_s`` so one word is one stop."""

    def __init__(self, checkpoint: SpotterCheckpoint, threshold: float | None = None, hop_s: float = HOP_S,
                 refractory_s: float = 1.0) -> None:
        self.net = StopNet(checkpoint.channels)
        self.net.load_state_dict(checkpoint.state_dict)
        self.net.eval()
        self.threshold = checkpoint.threshold if threshold is None else threshold
        self.hop = max(1, round(hop_s * FRAME_RATE))
        self.refractory_frames = int(refractory_s * FRAME_RATE)
        self.confirm = checkpoint.confirm
        self.reset()

    @classmethod
    def load(cls, path: Path | None = None, **kwargs: float) -> StopSpotter:
        return cls(SpotterCheckpoint.load(path or SHIPPED), **kwargs)

    def reset(self) -> None:
        self._audio = np.zeros(0, np.float32)  # samples not yet turned into whole frames
        self._frames = np.zeros((0, N_MELS), np.float32)
        self._frames_total = 0  # frames produced since reset
        self._next_decision = CONTEXT_FRAMES
        self._quiet_until = 0
        self._run = 0  # decisions in a row at or over the threshold

    def probabilities(self, windows: np.ndarray) -> np.ndarray:
        with torch.inference_mode():
            return torch.sigmoid(self.net(torch.from_numpy(windows))).numpy()

    def feed(self, block: np.ndarray) -> StopHeard | None:
        self._audio = np.concatenate([self._audio, np.asarray(block, np.float32)])
        feats = log_mel(self._audio)
        if len(feats):
            self._audio = self._audio[len(feats) * HOP:]  # frame k starts at sample k * HOP: keep the overlap
            self._frames = np.concatenate([self._frames, feats])[-(CONTEXT_FRAMES + len(feats) + self.hop):]
            self._frames_total += len(feats)
        heard = None
        while self._next_decision <= self._frames_total:
            decision, self._next_decision = self._next_decision, self._next_decision + self.hop
            end = len(self._frames) - (self._frames_total - decision)
            if end < CONTEXT_FRAMES or decision < self._quiet_until or heard is not None:
                continue
            t0 = time.perf_counter()
            p = float(self.probabilities(normalise(self._frames[end - CONTEXT_FRAMES:end])[None])[0])
            self._run = self._run + 1 if p >= self.threshold else 0
            if self._run >= self.confirm:
                self._run = 0
                t = ((decision - 1) * HOP + WINDOW) / SAMPLE_RATE  # the end of the audio this decision saw
                heard = StopHeard(t_s=t, probability=p, compute_s=time.perf_counter() - t0)
                self._quiet_until = decision + self.refractory_frames
        return heard
