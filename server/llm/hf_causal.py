"""A local Hugging Face causal LM in torch: the embedded model and any Llama-family checkpoint.

All four operations of :class:`~server.llm.base.LLMBackend` run in-process. Model calls hold one
lock: with a single torch thread, two concurrent forwards only thrash the caches, and the KV-prefix
cache below is shared state. Batching concurrent requests is the job of a micro-batcher above this.
"""

from __future__ import annotations

import copy
import threading
from collections import OrderedDict
from collections.abc import Sequence
from pathlib import Path

import torch
from transformers import AutoModelForCausalLM, AutoTokenizer

from server.llm.base import HiddenStates, LLMBackend, cut_at_stop

_DTYPES = {"float32": torch.float32, "bfloat16": torch.bfloat16, "float16": torch.float16}

#: How many distinct scoring prefixes (API catalogues, few-shot blocks) keep their KV states.
_PREFIX_CACHE_SIZE = 8


class HFCausalLM(LLMBackend):
    """Backend over ``transformers.AutoModelForCausalLM`` loaded from a local folder."""

    def __init__(self, model_dir: Path, *, name: str, dtype: str = "bfloat16", device: str = "cpu",
                 max_new_tokens: int = 160, max_input_tokens: int = 2048) -> None:
        self.name = name
        self.model_dir = Path(model_dir)
        self.dtype = _DTYPES[dtype]
        self.device = torch.device(device)
        self.max_new_tokens = max_new_tokens
        self.max_input_tokens = max_input_tokens
        self.tokenizer = AutoTokenizer.from_pretrained(self.model_dir)
        if self.tokenizer.pad_token_id is None:
            self.tokenizer.pad_token = self.tokenizer.eos_token
        self.model = AutoModelForCausalLM.from_pretrained(self.model_dir, dtype=self.dtype)
        self.model.to(self.device).eval()
        self._lock = threading.Lock()
        self._prefix_cache: OrderedDict[str, tuple[torch.Tensor, object]] = OrderedDict()

    # -- shape -------------------------------------------------------------------------------------
    @property
    def num_layers(self) -> int:
        return int(self.model.config.num_hidden_layers)

    @property
    def hidden_size(self) -> int:
        return int(self.model.config.hidden_size)

    # -- prompts -----------------------------------------------------------------------------------
    def chat_prompt(self, user: str, system: str | None = None) -> str:
        messages = ([{"role": "system", "content": system}] if system else []) + [
            {"role": "user", "content": user}]
        if self.tokenizer.chat_template:
            return self.tokenizer.apply_chat_template(messages, tokenize=False, add_generation_prompt=True)
        head = f"{system}\n\n" if system else ""
        return f"{head}User: {user}\nAssistant:"

    def _encode(self, texts: Sequence[str], padding_side: str) -> dict[str, torch.Tensor]:
        self.tokenizer.padding_side = padding_side
        enc = self.tokenizer(list(texts), return_tensors="pt", padding=True, truncation=True,
                             max_length=self.max_input_tokens, add_special_tokens=False)
        return {k: v.to(self.device) for k, v in enc.items()}

    def _ids(self, text: str) -> list[int]:
        return self.tokenizer(text, add_special_tokens=False).input_ids

    # -- hidden states -----------------------------------------------------------------------------
    def hidden_states(self, texts: Sequence[str], layers: Sequence[int]) -> HiddenStates:
        if not texts:
            raise ValueError("hidden_states needs at least one text")
        n = self.num_layers
        resolved = tuple(layer if layer >= 0 else n + 1 + layer for layer in layers)
        if any(not 0 <= layer <= n for layer in resolved):
            raise ValueError(f"layers must lie in [-{n + 1}, {n}], got {list(layers)}")
        enc = self._encode(texts, "right")
        with self._lock, torch.inference_mode():
            out = self.model(**enc, output_hidden_states=True, use_cache=False)
        states = torch.stack([out.hidden_states[layer] for layer in resolved])
        return HiddenStates(layers=resolved, states=states, mask=enc["attention_mask"])

    # -- generation --------------------------------------------------------------------------------
    def generate(self, prompts: Sequence[str], max_new_tokens: int | None = None,
                 adapter: str | None = None, stop: Sequence[str] = ()) -> list[str]:
        if not prompts:
            return []
        self.resolve_adapter(adapter)
        enc = self._encode(prompts, "left")
        budget = min(max_new_tokens or self.max_new_tokens, self.max_new_tokens)
        with self._lock, torch.inference_mode():
            out = self.model.generate(
                **enc, max_new_tokens=budget, do_sample=False, temperature=None, top_p=None, top_k=None,
                pad_token_id=self.tokenizer.pad_token_id, eos_token_id=self.tokenizer.eos_token_id,
                stop_strings=list(stop) or None, tokenizer=self.tokenizer if stop else None)
        new_tokens = out[:, enc["input_ids"].shape[1]:]
        texts = self.tokenizer.batch_decode(new_tokens, skip_special_tokens=True)
        return [cut_at_stop(t, stop).strip() for t in texts]

    # -- scoring -----------------------------------------------------------------------------------
    def _prefix_state(self, prefix: str) -> tuple[torch.Tensor, object] | None:
        """Logits of the last prefix token and a KV cache of the prefix, computed once per prefix."""
        if not prefix:
            return None
        hit = self._prefix_cache.get(prefix)
        if hit is not None:
            self._prefix_cache.move_to_end(prefix)
            return hit
        ids = torch.tensor([self._ids(prefix)], device=self.device)
        out = self.model(input_ids=ids, use_cache=True)
        state = (out.logits[:, -1, :], out.cache)
        self._prefix_cache[prefix] = state
        while len(self._prefix_cache) > _PREFIX_CACHE_SIZE:
            self._prefix_cache.popitem(last=False)
        return state

    def score(self, context: str, candidates: Sequence[str], prefix: str = "") -> list[float]:
        if not candidates:
            return []
        if not prefix and not context:
            raise ValueError("score needs a non-empty prefix or context")
        cand_ids = [self._ids(c) for c in candidates]
        if any(not ids for ids in cand_ids):
            raise ValueError("every candidate must be non-empty")
        ctx_ids = self._ids(context)
        with self._lock, torch.inference_mode():
            state = self._prefix_state(prefix)
            past = copy.deepcopy(state[1]) if state else None
            past_len = past.get_seq_length() if past is not None else 0
            if ctx_ids:
                ctx = torch.tensor([ctx_ids], device=self.device)
                mask = torch.ones(1, past_len + len(ctx_ids), dtype=torch.long, device=self.device)
                out = self.model(input_ids=ctx, attention_mask=mask, cache=past, use_cache=True)
                first_logits, past = out.logits[:, -1, :], out.cache
            else:
                first_logits = state[0]
            seen = past.get_seq_length()
            width = max(len(ids) for ids in cand_ids)
            batch = len(cand_ids)
            pad = self.tokenizer.pad_token_id
            tokens = torch.full((batch, width), pad, dtype=torch.long, device=self.device)
            valid = torch.zeros((batch, width), dtype=torch.long, device=self.device)
            for row, ids in enumerate(cand_ids):
                tokens[row, : len(ids)] = torch.tensor(ids, device=self.device)
                valid[row, : len(ids)] = 1
            first_lp = torch.log_softmax(first_logits.float(), dim=-1)[0, tokens[:, 0]]
            total = first_lp.clone()
            if width > 1:
                past.batch_repeat_interleave(batch)
                mask = torch.cat([torch.ones(batch, seen, dtype=torch.long, device=self.device), valid], 1)
                out = self.model(input_ids=tokens, attention_mask=mask, cache=past, use_cache=True)
                logp = torch.log_softmax(out.logits[:, :-1, :].float(), dim=-1)
                nxt = tokens[:, 1:]
                picked = logp.gather(-1, nxt.unsqueeze(-1)).squeeze(-1) * valid[:, 1:]
                total = total + picked.sum(dim=1)
        return [float(x) for x in total]
