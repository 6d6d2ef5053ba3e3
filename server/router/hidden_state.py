"""The paper's semantic router: the LLM's hidden state at layer n−L, pooled, through a three-layer MLP.

L is the number of top layers the knowledge adapters occupy, so routing reuses the forward pass the
adapted model makes anyway. Classes: ``general`` (base model), ``medical`` (QA adapter) and ``robot``
(robot adapter / planner). Below a confidence calibrated on held-out data the router abstains
(intent ``unsure``) and the user is asked to rephrase.
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import torch
from torch import nn

from server.llm.base import LLMBackend
from shared.routing import Intent, RouteResult

METHOD = "hidden-state-mlp"
CLASSES = ("general", "medical", "robot")
CLASS_INTENT = {"general": Intent.qa, "medical": Intent.qa, "robot": Intent.robot}
#: The knowledge adapter each class selects (the paper's P_l); "base" means no adapter.
CLASS_ADAPTER = {"general": "base", "medical": "qa", "robot": "robot"}
SHIPPED = Path(__file__).resolve().parent / "weights" / "smollm2_135m_router.pt"
FEATURE_BATCH = 32
#: The intent is clear from a request's opening; longer texts are cut here (training and serving alike):
#: 300 characters keep feature extraction at ~3 s per batch of 32 on 2 cores (1,000 took ~10 s).
MAX_CHARS = 300


class RouterMLP(nn.Module):
    """hidden → 256 → 64 → classes, GELU between, dropout on the input side."""

    def __init__(self, hidden: int, n_classes: int = len(CLASSES), width: int = 256, dropout: float = 0.1) -> None:
        super().__init__()
        self.net = nn.Sequential(nn.LayerNorm(hidden), nn.Dropout(dropout), nn.Linear(hidden, width), nn.GELU(),
                                 nn.Linear(width, 64), nn.GELU(), nn.Linear(64, n_classes))

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        return self.net(features)


def router_features(llm: LLMBackend, texts: Sequence[str], layer: int) -> torch.Tensor:
    """(len(texts), hidden) mean-pooled hidden states at ``layer``, in float32."""
    texts = [t[:MAX_CHARS] for t in texts]
    chunks = [llm.hidden_states(texts[i:i + FEATURE_BATCH], [layer]).pooled("mean")[0]
              for i in range(0, len(texts), FEATURE_BATCH)]
    return torch.cat(chunks)


class FeatureCache:
    """A thread-safe LRU of pooled features keyed by (layer, text), shared by the router and the live head.

    ``Services.plan`` asks the live-command head and then the router about the same text at the same
    layer; with one cache between them the model runs one forward for both. Texts are cut at
    ``MAX_CHARS`` before the lookup, exactly as ``router_features`` cuts them. Missing texts are computed
    outside the lock (two threads asking for the same new text may both compute it; the results agree).
    """

    def __init__(self, maxsize: int = 512) -> None:
        if maxsize < 1:
            raise ValueError("maxsize must be at least 1")
        self.maxsize = maxsize
        self._items: OrderedDict[tuple[int, str], torch.Tensor] = OrderedDict()
        self._lock = threading.Lock()
        self.hits = 0
        self.misses = 0

    def __len__(self) -> int:
        return len(self._items)

    def clear(self) -> None:
        with self._lock:
            self._items.clear()

    def features(self, llm: LLMBackend, texts: Sequence[str], layer: int) -> torch.Tensor:
        """``router_features(llm, texts, layer)``, computing only the texts not seen recently."""
        keys = [(layer, t[:MAX_CHARS]) for t in texts]
        found: dict[tuple[int, str], torch.Tensor] = {}
        with self._lock:
            for key in keys:
                if key in self._items:
                    self._items.move_to_end(key)
                    found[key] = self._items[key]
            self.hits += sum(k in found for k in keys)
        missing = list(dict.fromkeys(k[1] for k in keys if k not in found))
        if missing:
            fresh = router_features(llm, missing, layer)
            with self._lock:
                self.misses += len(missing)
                for text, row in zip(missing, fresh, strict=True):
                    found[(layer, text)] = self._items[(layer, text)] = row.clone()
                    self._items.move_to_end((layer, text))
                while len(self._items) > self.maxsize:
                    self._items.popitem(last=False)
        return torch.stack([found[k] for k in keys])


@dataclass
class RouterCheckpoint:
    layer: int
    hidden_size: int
    threshold: float
    model_name: str
    state_dict: dict
    metrics: dict

    def save(self, path: Path) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        torch.save(self.__dict__, path)

    @classmethod
    def load(cls, path: Path) -> RouterCheckpoint:
        return cls(**torch.load(path, map_location="cpu", weights_only=True))


class HiddenStateRouter:
    method = METHOD

    def __init__(self, llm: LLMBackend, checkpoint: RouterCheckpoint, cache: FeatureCache | None = None) -> None:
        if checkpoint.hidden_size != llm.hidden_size:
            raise ValueError(f"router checkpoint expects hidden size {checkpoint.hidden_size}, the model has "
                             f"{llm.hidden_size}: train one with `uspilot train router`")
        self.llm = llm
        self.checkpoint = checkpoint
        self.cache = cache
        self.mlp = RouterMLP(checkpoint.hidden_size)
        self.mlp.load_state_dict(checkpoint.state_dict)
        self.mlp.eval()

    def features(self, texts: Sequence[str]) -> torch.Tensor:
        if self.cache is not None:
            return self.cache.features(self.llm, texts, self.checkpoint.layer)
        return router_features(self.llm, texts, self.checkpoint.layer)

    def probabilities(self, texts: Sequence[str]) -> torch.Tensor:
        with torch.inference_mode():
            return torch.softmax(self.mlp(self.features(texts)), dim=-1)

    def decide(self, probs: torch.Tensor) -> RouteResult:
        scores = {c: round(float(p), 6) for c, p in zip(CLASSES, probs, strict=True)}
        best = CLASSES[int(probs.argmax())]
        if float(probs.max()) < self.checkpoint.threshold:
            return RouteResult(intent=Intent.unsure, scores=scores, adapter=None, method=METHOD)
        adapter = CLASS_ADAPTER[best]
        # Until the adapters are trained and loaded, the chosen class runs on the base model.
        used = adapter if adapter in self.llm.adapters else "base"
        return RouteResult(intent=CLASS_INTENT[best], scores=scores, adapter=used, method=METHOD)

    def route(self, text: str) -> RouteResult:
        return self.decide(self.probabilities([text])[0])

    def route_many(self, texts: Sequence[str]) -> list[RouteResult]:
        return [self.decide(p) for p in self.probabilities(texts)]
