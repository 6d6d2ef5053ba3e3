"""Generation through an OpenAI-compatible HTTP server (vLLM in production).

Such servers expose text, not hidden states, so the router and LLMEG's vertex features still need a
local model; ``score`` uses the completions API's prompt log-probabilities (``echo`` + ``logprobs``),
which vLLM supports, to keep constrained choices on the big model.
"""

from __future__ import annotations

from collections.abc import Sequence

import httpx

from server.llm.base import BackendCapabilityError, HiddenStates, LLMBackend, cut_at_stop


class OpenAICompatibleLLM(LLMBackend):
    """Talks to ``/v1/completions`` of a vLLM (or any OpenAI-compatible) server."""

    def __init__(self, base_url: str, model: str, api_key: str = "EMPTY", timeout_s: float = 60.0,
                 max_new_tokens: int = 160, num_layers: int = 32, hidden_size: int = 4096) -> None:
        self.name = f"openai:{model}"
        self.model = model
        self.max_new_tokens = max_new_tokens
        self._num_layers, self._hidden = num_layers, hidden_size
        self._client = httpx.Client(base_url=base_url.rstrip("/"), timeout=timeout_s,
                                    headers={"Authorization": f"Bearer {api_key}"})

    @property
    def num_layers(self) -> int:
        return self._num_layers

    @property
    def hidden_size(self) -> int:
        return self._hidden

    def chat_prompt(self, user: str, system: str | None = None) -> str:
        # Llama-3 instruct format; vLLM applies no template to /completions.
        sys_part = (f"<|start_header_id|>system<|end_header_id|>\n\n{system}<|eot_id|>" if system else "")
        return (f"<|begin_of_text|>{sys_part}<|start_header_id|>user<|end_header_id|>\n\n{user}<|eot_id|>"
                "<|start_header_id|>assistant<|end_header_id|>\n\n")

    def hidden_states(self, texts: Sequence[str], layers: Sequence[int]) -> HiddenStates:
        raise BackendCapabilityError("an OpenAI-compatible server exposes no hidden states; "
                                     "configure a local 'embedded' or 'hf' backend for routing")

    def _complete(self, payload: dict) -> dict:
        resp = self._client.post("/completions", json={"model": self.model, **payload})
        resp.raise_for_status()
        return resp.json()

    def generate(self, prompts: Sequence[str], max_new_tokens: int | None = None,
                 adapter: str | None = None, stop: Sequence[str] = ()) -> list[str]:
        if not prompts:
            return []
        self.resolve_adapter(adapter)
        body = self._complete({"prompt": list(prompts), "temperature": 0.0,
                               "max_tokens": min(max_new_tokens or self.max_new_tokens, self.max_new_tokens),
                               **({"stop": list(stop)} if stop else {})})
        choices = sorted(body["choices"], key=lambda c: c["index"])
        return [cut_at_stop(c["text"], stop).strip() for c in choices]

    def score(self, context: str, candidates: Sequence[str], prefix: str = "") -> list[float]:
        return self.score_pairs([(prefix + context, c) for c in candidates])

    def score_pairs(self, pairs: Sequence[tuple[str, str]]) -> list[float]:
        """Prompt log-probabilities of the continuation's tokens (those starting at or after the end of
        the context, by ``text_offset``), with ``echo`` and no generated token."""
        if not pairs:
            return []
        body = self._complete({"prompt": [ctx + cont for ctx, cont in pairs], "max_tokens": 0, "echo": True,
                               "logprobs": 1, "temperature": 0.0})
        scores = []
        for choice in sorted(body["choices"], key=lambda c: c["index"]):
            head = len(pairs[choice["index"]][0])
            lp = choice["logprobs"]
            total = sum(tok_lp for off, tok_lp in zip(lp["text_offset"], lp["token_logprobs"], strict=True)
                        if off >= head and tok_lp is not None)
            scores.append(float(total))
        return scores
