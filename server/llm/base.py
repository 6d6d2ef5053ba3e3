"""The contract every language-model backend fulfils.

The router needs hidden states at a chosen layer, the planner needs embeddings and constrained
choices (log-likelihood of candidate continuations), QA needs generation. Keeping all of them behind
one interface lets the embedded 135M model on CPU and an 8B model on a GPU swap by configuration.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import torch

Pooling = Literal["mean", "last"]


class ModelNotAvailableError(RuntimeError):
    """The configured model cannot be found; the message names the command that installs it."""


class BackendCapabilityError(RuntimeError):
    """The backend cannot do this (e.g. an HTTP generation server exposes no hidden states)."""


class AdapterNotFoundError(KeyError):
    """A request named a knowledge adapter that this backend has not loaded."""


@dataclass(frozen=True)
class HiddenStates:
    """Hidden states of a right-padded batch.

    ``states`` has shape (len(layers), batch, tokens, hidden); ``mask`` (batch, tokens) is 1 on real
    tokens, so pooling never averages padding in.
    """

    layers: tuple[int, ...]
    states: torch.Tensor
    mask: torch.Tensor

    def pooled(self, pooling: Pooling = "mean") -> torch.Tensor:
        """(len(layers), batch, hidden) summary vectors, in float32."""
        states = self.states.float()
        mask = self.mask.to(states.dtype)
        if pooling == "mean":
            weights = mask / mask.sum(dim=1, keepdim=True).clamp(min=1.0)
            return torch.einsum("lbth,bt->lbh", states, weights)
        last = (self.mask.sum(dim=1) - 1).clamp(min=0)
        return states[:, torch.arange(states.shape[1]), last, :]


class LLMBackend(ABC):
    """A causal language model seen through the four operations USPilot needs."""

    #: Human-readable identity, reported in /health and in benchmark output.
    name: str

    @property
    @abstractmethod
    def num_layers(self) -> int:
        """Number of transformer blocks N (hidden-state layer indices run 0..N, 0 = embeddings)."""

    @property
    @abstractmethod
    def hidden_size(self) -> int: ...

    @property
    def adapters(self) -> tuple[str, ...]:
        """Names of the knowledge adapters loaded next to the base model ("base" is implicit)."""
        return ()

    @abstractmethod
    def chat_prompt(self, user: str, system: str | None = None) -> str:
        """``user`` wrapped in the model's own chat template, ready for generation."""

    @abstractmethod
    def hidden_states(self, texts: Sequence[str], layers: Sequence[int]) -> HiddenStates:
        """Hidden states of ``texts`` after each of ``layers`` (negative indices count from the top)."""

    def embed(self, texts: Sequence[str], layer: int = -1, pooling: Pooling = "mean") -> torch.Tensor:
        """(batch, hidden) pooled float32 vectors at one layer."""
        return self.hidden_states(texts, [layer]).pooled(pooling)[0]

    @abstractmethod
    def generate(
        self,
        prompts: Sequence[str],
        max_new_tokens: int | None = None,
        adapter: str | None = None,
        stop: Sequence[str] = (),
    ) -> list[str]:
        """Greedy continuations of a batch of prompts, cut at the first stop string."""

    @abstractmethod
    def score(self, context: str, candidates: Sequence[str], prefix: str = "") -> list[float]:
        """Total log-probability of each candidate continuing ``prefix + context``.

        ``prefix`` is the long, shared part (an API catalogue, few-shot examples): backends may cache
        its key/value states so that repeated choices against the same catalogue stay cheap.
        """

    @abstractmethod
    def score_pairs(self, pairs: Sequence[tuple[str, str]]) -> list[float]:
        """Total log-probability of each ``continuation`` after its own ``context``, in one batch.

        The general form behind noisy-channel choices, where the candidates differ in the context
        (an API's description) and the continuation is the same request text.
        """

    def score_continuation(self, contexts: Sequence[str], continuation: str) -> list[float]:
        """log P(continuation | context_i) for each context: a noisy-channel choice among contexts.

        Backends may cache the contexts' states, since the same set (a graph's API descriptions) is
        scored against every subtask.
        """
        return self.score_pairs([(ctx, continuation) for ctx in contexts])

    def resolve_adapter(self, adapter: str | None) -> str | None:
        """``None`` for the base model, else the adapter's name; unknown names are an error, not a
        silent fallback, because a wrong adapter changes what the robot is told to do."""
        if adapter in (None, "base"):
            return None
        if adapter not in self.adapters:
            raise AdapterNotFoundError(f"adapter {adapter!r} is not loaded (available: base"
                                       f"{''.join(', ' + a for a in self.adapters)})")
        return adapter


def cut_at_stop(text: str, stop: Sequence[str]) -> str:
    """``text`` up to (not including) the earliest stop string."""
    cut = len(text)
    for s in stop:
        i = text.find(s)
        if i != -1:
            cut = min(cut, i)
    return text[:cut]


def compute_dtype(llm: LLMBackend) -> str:
    """The dtype an in-process backend computes in ("float32", "bfloat16"), "" for a remote one: for reports."""
    return str(getattr(llm, "dtype", "")).removeprefix("torch.")


def feature_precision(llm: LLMBackend) -> str:
    """What the router's features were computed in: "int8" when the lower blocks run on int8 copies
    (``llm.feature_quantization``), else the compute dtype. Recorded beside every trained head, since a
    head serves best on the features it was trained on."""
    return "int8" if getattr(llm, "feature_int8", False) else compute_dtype(llm)
