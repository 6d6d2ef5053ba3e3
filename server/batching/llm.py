"""An :class:`LLMBackend` that sends every model call through one :class:`MicroBatcher`.

Batchable calls (hidden states at the same layers, generations with the same budget and stop
strings — whatever their knowledge adapters: each row keeps its own, in one forward —, scored pairs) from concurrent requests are concatenated into one forward and split
back per caller; the rest (prefix-cached scoring) run alone but still on the batcher's one worker,
so model calls never contend for the two cores.
"""

from __future__ import annotations

from collections.abc import Callable, Hashable, Sequence
from typing import Any

from server.batching.batcher import BatchObserver, MicroBatcher
from server.llm.base import HiddenStates, LLMBackend
from server.settings import BatchingSettings


def split_hidden_states(hs: HiddenStates, sizes: Sequence[int]) -> list[HiddenStates]:
    """Per-caller slices of a right-padded batch, each trimmed to its own longest row, so a caller
    sees the shapes it would have seen alone."""
    out, start = [], 0
    for n in sizes:
        mask = hs.mask[start:start + n]
        width = int(mask.sum(dim=1).max()) if n else 0
        out.append(HiddenStates(layers=hs.layers, states=hs.states[:, start:start + n, :width], mask=mask[:, :width]))
        start += n
    return out


def _split(flat: Sequence[Any], sizes: Sequence[int]) -> list[list[Any]]:
    out, start = [], 0
    for n in sizes:
        out.append(list(flat[start:start + n]))
        start += n
    return out


class BatchedLLM(LLMBackend):
    def __init__(self, inner: LLMBackend, settings: BatchingSettings, observer: BatchObserver | None = None) -> None:
        self.inner = inner
        self.name = inner.name
        self.batcher = MicroBatcher(self._run, max_batch=settings.max_batch, max_wait_s=settings.max_wait_ms / 1e3,
                                    max_queue=settings.max_queue, name="llm", observer=observer)

    # ------------------------------------------------------------------ the batch function
    def _run(self, key: Hashable, items: Sequence[Any]) -> list[Any]:
        op = key[0]
        if op == "solo":  # one call, run as it came: items are zero-argument callables
            return [fn() for fn in items]
        sizes = [len(x) for x in items]
        flat = [x for item in items for x in item]
        if op == "hidden":
            return split_hidden_states(self.inner.hidden_states(flat, list(key[1])), sizes)
        if op == "generate":
            _, budget, stop = key
            prompts, rows = [p for p, _ in flat], [a for _, a in flat]
            # One name when the batch agrees (any backend), else one per row (the in-process model's
            # adapter bank runs a mixed batch in one forward: the paper's P_l per request).
            adapter = rows[0] if len(set(rows)) == 1 else rows
            return _split(self.inner.generate(prompts, max_new_tokens=budget, adapter=adapter, stop=stop), sizes)
        if op == "pairs":
            return _split(self.inner.score_pairs(flat), sizes)
        raise ValueError(f"unknown batch operation {op!r}")

    def _solo(self, fn: Callable[[], Any]) -> Any:
        return self.batcher.call(("solo",), fn, alone=True)

    def close(self) -> None:
        self.batcher.close()

    # ------------------------------------------------------------------ the backend contract
    @property
    def num_layers(self) -> int:
        return self.inner.num_layers

    @property
    def hidden_size(self) -> int:
        return self.inner.hidden_size

    @property
    def adapters(self) -> tuple[str, ...]:
        return self.inner.adapters

    def chat_prompt(self, user: str, system: str | None = None) -> str:
        return self.inner.chat_prompt(user, system)

    def hidden_states(self, texts: Sequence[str], layers: Sequence[int]) -> HiddenStates:
        if not texts:
            raise ValueError("hidden_states needs at least one text")
        return self.batcher.call(("hidden", tuple(layers)), list(texts))

    def generate(self, prompts: Sequence[str], max_new_tokens: int | None = None, adapter: str | None = None,
                 stop: Sequence[str] = ()) -> list[str]:
        if not prompts:
            return []
        used = self.resolve_adapter(adapter)  # refuse an unknown adapter in the caller, not in the batch
        return self.batcher.call(("generate", max_new_tokens, tuple(stop)), [(p, used) for p in prompts])

    def score(self, context: str, candidates: Sequence[str], prefix: str = "") -> list[float]:
        return self._solo(lambda: self.inner.score(context, candidates, prefix))

    def score_pairs(self, pairs: Sequence[tuple[str, str]]) -> list[float]:
        if not pairs:
            return []
        return self.batcher.call(("pairs",), list(pairs))

    def score_continuation(self, contexts: Sequence[str], continuation: str) -> list[float]:
        # The backend caches the contexts' states (a graph's API descriptions); keep that path.
        return self._solo(lambda: self.inner.score_continuation(contexts, continuation))

    def __getattr__(self, name: str) -> Any:
        # Backend-specific extras (a tokenizer, an encoder) stay reachable; they bypass batching.
        return getattr(self.inner, name)
