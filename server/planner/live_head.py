"""The trained live-command head: "that hurts", "stop", "carry on" → one live-control API, or None.

A spoken command that arrives while a scan runs must become a single live-control step (the graph's
APIs with no edges, see ``live_control_apis``). The head is a small MLP (``RouterMLP`` with six
outputs) over the very features the hidden-state router reads — the mean-pooled hidden state at the
router checkpoint's layer — so with the shared ``FeatureCache`` routing and the live check cost one
forward between them, and the noisy-channel ``LiveCommandDetector`` (one scoring pass per live API,
~100 ms) is not needed. Classes: ``none`` (anything else: examination requests, questions) and the
five live APIs. ``detect`` answers the API only when the top class is a live API held with at least
the threshold calibrated at training time (``uspilot train live``, server/train/live.py); otherwise
None, and the request goes the normal way (router, then planner).

A checkpoint with ``sentence_dim`` > 0 also reads the request's all-MiniLM-L6-v2 vector beside those
features. Why: layer 6 of a 135M model keeps the topic of "more pressure" / "less pressure" and loses
the direction. Measured on the same int8 features and splits, the head alone (served decision, before
the detector's fallback) naming the exact API of the live commands: LLM features only, val 0.69–0.73
and test 0.67–0.72 (seeds 0–2); with the sentence vector scaled by 10, val 0.82–0.84, test 0.77–0.81;
by 30 (chosen on val), val 0.89–0.91, test 0.79–0.85 (seeds 0–1); by 100, val 0.91, test 0.83 with
three "press more gently by N newtons" read as increase_force. No non-live val text fired at 10 or 30.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import torch

from server.llm.base import LLMBackend
from server.llm.sentence_encoder import RecentSentences, SentenceEncoder, get_sentence_encoder
from server.router.hidden_state import MAX_CHARS, FeatureCache, RouterMLP, router_features

METHOD = "live-head-mlp"
NONE = "none"
LIVE_CLASSES = (NONE, "interrupt", "continue", "increase_force", "decrease_force", "emergency_stop")
#: The APIs that make the robot stop or press less: a stop request mapped to any of them is safe.
STOP_DIRECTION = frozenset({"interrupt", "emergency_stop", "decrease_force"})
SHIPPED = Path(__file__).resolve().parent / "weights" / "live_head.pt"
#: The unit-norm sentence vector is scaled before it joins the LLM features (per-dimension std ~0.9,
#: norm ~140), so the MLP's input LayerNorm does not shrink its 384 dimensions to nothing; 30 was best
#: on val of 1, 10, 30 and 100 (module docstring). A checkpoint keeps the scale it was trained with.
SENTENCE_SCALE = 30.0


@dataclass
class LiveHeadCheckpoint:
    layer: int
    hidden_size: int
    threshold: float
    model_name: str
    classes: tuple[str, ...] = LIVE_CLASSES
    state_dict: dict = field(default_factory=dict)
    metrics: dict = field(default_factory=dict)
    #: The sentence vector's size appended to the LLM features (0: LLM features only, older checkpoints).
    sentence_dim: int = 0
    sentence_scale: float = SENTENCE_SCALE

    @property
    def input_size(self) -> int:
        return self.hidden_size + self.sentence_dim

    def save(self, path: Path) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        torch.save({**self.__dict__, "classes": list(self.classes)}, path)

    @classmethod
    def load(cls, path: Path) -> LiveHeadCheckpoint:
        raw = torch.load(path, map_location="cpu", weights_only=True)
        return cls(**{**raw, "classes": tuple(raw["classes"])})


def head_features(llm_features: torch.Tensor, texts: Sequence[str], encoder: SentenceEncoder | RecentSentences | None,
                  scale: float = SENTENCE_SCALE) -> torch.Tensor:
    """The head's input: the router's pooled LLM features, with the scaled sentence vector beside them
    when there is an encoder. One function for training and serving, so both see the same input."""
    if encoder is None:
        return llm_features
    sentence = encoder.encode([t[:MAX_CHARS] for t in texts]).to(llm_features.dtype)
    return torch.cat([llm_features, scale * sentence], dim=-1)


@dataclass(frozen=True)
class LiveDecision:
    """The head's reading of one text: its top class, that class's probability, and the API (or None)."""

    label: str
    confidence: float
    api: str | None


class LiveCommandHead:
    """``detect(text)``: the live-control API a request asks for, or None (same interface as the detector)."""

    method = METHOD

    def __init__(self, llm: LLMBackend, checkpoint: LiveHeadCheckpoint, cache: FeatureCache | None = None,
                 apis: Sequence[str] | None = None, stop_threshold: float | None = None,
                 encoder: SentenceEncoder | RecentSentences | None = None) -> None:
        if checkpoint.hidden_size != llm.hidden_size:
            raise ValueError(f"live-head checkpoint expects hidden size {checkpoint.hidden_size}, the model has "
                             f"{llm.hidden_size}: train one with `uspilot train live`")
        if checkpoint.classes[0] != NONE:
            raise ValueError(f"live-head classes must start with {NONE!r}, got {checkpoint.classes}")
        unknown = set(checkpoint.classes[1:]) - set(apis) if apis is not None else set()
        if unknown:
            raise ValueError(f"live-head classes {sorted(unknown)} are not live-control APIs of this graph")
        if checkpoint.sentence_dim and encoder is None:
            encoder = get_sentence_encoder()
        if encoder is not None and checkpoint.sentence_dim != encoder.dim:
            raise ValueError(f"live-head checkpoint expects a {checkpoint.sentence_dim}-d sentence vector, the "
                             f"encoder gives {encoder.dim}: train one with `uspilot train live`")
        self.llm = llm
        self.checkpoint = checkpoint
        #: The sentence encoder the checkpoint reads (None: LLM features only).
        self.encoder = encoder if checkpoint.sentence_dim else None
        self.classes = checkpoint.classes
        self.cache = cache
        #: Stop-direction classes may fire below the calibrated threshold: see :meth:`decide`.
        self.stop_threshold = checkpoint.threshold if stop_threshold is None else min(stop_threshold,
                                                                                      checkpoint.threshold)
        self.mlp = RouterMLP(checkpoint.input_size, n_classes=len(checkpoint.classes))
        self.mlp.load_state_dict(checkpoint.state_dict)
        self.mlp.eval()

    @property
    def layer(self) -> int:
        return self.checkpoint.layer

    @property
    def threshold(self) -> float:
        return self.checkpoint.threshold

    def features(self, texts: Sequence[str]) -> torch.Tensor:
        if self.cache is not None:
            pooled = self.cache.features(self.llm, texts, self.layer)
        else:
            pooled = router_features(self.llm, texts, self.layer)
        return head_features(pooled, texts, self.encoder, self.checkpoint.sentence_scale)

    def probabilities(self, texts: Sequence[str]) -> torch.Tensor:
        """(len(texts), len(classes)) class probabilities."""
        with torch.inference_mode():
            return torch.softmax(self.mlp(self.features(texts)), dim=-1)

    def decide(self, probs: torch.Tensor) -> LiveDecision:
        """The two errors cost differently. Reading "ouch, that hurts" as nothing leaves a patient in
        pain under a pressing probe; reading a request as "pause" or "gentler" at worst pauses a scan.
        So interrupt / emergency_stop / decrease_force fire at ``stop_threshold`` (0.9 by default, set
        for the first head: stop recall 0.78 on its test split against 0.67 at 0.99). The head with the
        sentence vector: stop recall 0.84 of 55 at 0.9 against 0.80 at its calibrated 0.9691, with one
        false stop on 1,025 non-live rows and one on a press-harder request ("Up the force a little.").
        Continue and increase_force, which move the probe, keep the strict calibrated threshold."""
        k = int(probs.argmax())
        label, confidence = self.classes[k], float(probs[k])
        needed = self.stop_threshold if label in STOP_DIRECTION else self.threshold
        api = label if label != NONE and confidence >= needed else None
        return LiveDecision(label=label, confidence=confidence, api=api)

    def decision(self, text: str) -> LiveDecision:
        return self.decide(self.probabilities([text])[0])

    def detect(self, text: str) -> str | None:
        """The live-control API when the top class is one held with ≥ the calibrated threshold, else None."""
        return self.decision(text).api


def safe_fallback(decision: LiveDecision, detected: str | None) -> str | None:
    """What the noisy-channel detector's pick may become when the head leaned live but below its
    threshold. Errors may only fall on the safe side (pause, stop, press less): a head leaning to a
    stop-direction control gets that control whatever the detector says, the detector's own
    stop-direction pick is taken, and a probe-moving control (continue, increase_force) never comes
    from here: only the head's confident decision moves the probe. Why: the head leans increase_force
    (0.86) on "Back off 2 newtons.", and in bf16 the detector agreed, so the earlier rule (a motion
    pick when head and detector agree) pressed harder on a request to press less. Replayed on the
    test split's 40 single commands the stricter rule costs two right motion picks ("Harder please.",
    "Crank the force up five newtons."), and none on val. Before any of this, measured on the
    understanding bench: "Back off 2 newtons." became increase_force and "Abort!" a whole scan."""
    if detected in STOP_DIRECTION:
        return detected
    if decision.label in STOP_DIRECTION:
        return decision.label
    return None
