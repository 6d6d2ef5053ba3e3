"""A local Hugging Face causal LM in torch: the embedded model and any Llama-family checkpoint.

All four operations of :class:`~server.llm.base.LLMBackend` run in-process. Model calls hold one
lock: with a single torch thread, two concurrent forwards only thrash the caches, and the KV-prefix
cache below is shared state. Batching concurrent requests is the job of a micro-batcher above this.
"""

from __future__ import annotations

import contextlib
import copy
import threading
from collections import OrderedDict
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import torch
from transformers import AutoModelForCausalLM, AutoTokenizer, StoppingCriteria, StoppingCriteriaList

from server.llm.adapters.module import AdapterBank, AdapterCheckpoint, KnowledgeAdapter
from server.llm.base import HiddenStates, LLMBackend, cut_at_stop
from server.llm.int8_blocks import RowLengths, int8_copy, zero_padding

_DTYPES = {"float32": torch.float32, "bfloat16": torch.bfloat16, "float16": torch.float16}

#: How many distinct scoring prefixes (API catalogues, few-shot blocks) keep their KV states.
_PREFIX_CACHE_SIZE = 8


class HFCausalLM(LLMBackend):
    """Backend over ``transformers.AutoModelForCausalLM`` loaded from a local folder."""

    def __init__(self, model_dir: Path, *, name: str, dtype: str = "auto", device: str = "cpu",
                 max_new_tokens: int = 160, max_input_tokens: int = 2048, attn_implementation: str = "eager",
                 prompt_lookup_tokens: int = 0, feature_quantization: str = "none") -> None:
        self.name = name
        self.model_dir = Path(model_dir)
        self.device = torch.device(device)
        self.dtype = _DTYPES[resolve_dtype(dtype, self.device)]
        #: Left-padded batched generation is exact only where bf16 is native (see ``native_bf16``).
        self.batched_generation_ok = self.dtype != torch.bfloat16 or native_bf16(self.device)
        #: Whether hidden states below the top run through int8 copies of the lower blocks (see
        #: ``resolve_feature_quantization``); the copies are made on first use, kept in ``_int8_blocks``.
        self.feature_int8 = resolve_feature_quantization(feature_quantization, self.dtype, self.device)
        self._int8_blocks: list[torch.nn.Module] = []
        self._int8_rows = RowLengths()
        self.max_new_tokens = max_new_tokens
        self.max_input_tokens = max_input_tokens
        self.prompt_lookup_tokens = prompt_lookup_tokens
        self.tokenizer = AutoTokenizer.from_pretrained(self.model_dir)
        if self.tokenizer.pad_token_id is None:
            self.tokenizer.pad_token = self.tokenizer.eos_token
        self.model = AutoModelForCausalLM.from_pretrained(self.model_dir, dtype=self.dtype,
                                                          attn_implementation=attn_implementation)
        self.model.to(self.device).eval()
        self._lock = threading.Lock()
        self._prefix_cache: OrderedDict[str, tuple[torch.Tensor, object]] = OrderedDict()
        self._contexts_cache: OrderedDict[tuple[str, ...], _ContextBatch] = OrderedDict()
        #: Knowledge adapters (server/llm/adapters/), attached by :meth:`load_adapters`; None until then.
        self.adapter_bank: AdapterBank | None = None

    # -- shape -------------------------------------------------------------------------------------
    @property
    def num_layers(self) -> int:
        return int(self.model.config.num_hidden_layers)

    @property
    def hidden_size(self) -> int:
        return int(self.model.config.hidden_size)

    @property
    def adapters(self) -> tuple[str, ...]:
        return self.adapter_bank.names if self.adapter_bank is not None else ()

    def fresh_model(self, dtype: torch.dtype | None = None) -> torch.nn.Module:
        """A second copy of this backend's weights, loaded again (no adapter hooks, nothing shared), for
        code that modifies the model it runs on (peft injects its LoRA layers in place). ``dtype``
        defaults to the backend's (float32 trains ~20× faster than bfloat16 on a CPU without bf16 units)."""
        model = AutoModelForCausalLM.from_pretrained(self.model_dir, dtype=dtype or self.dtype,
                                                     attn_implementation=self.model.config._attn_implementation)
        return model.to(self.device).eval()

    def with_model(self, model: torch.nn.Module) -> HFCausalLM:
        """A backend over ``model`` (a modified copy of this one's, e.g. the QA LoRA baseline) that shares
        this backend's tokenizer and settings but not its lock, caches or knowledge adapters."""
        twin = copy.copy(self)
        twin.model = model
        twin._lock = threading.Lock()
        twin._prefix_cache = OrderedDict()
        twin._contexts_cache = OrderedDict()
        twin._int8_blocks, twin._int8_rows = [], RowLengths()
        twin.adapter_bank = None
        return twin

    def load_adapters(self, paths: Sequence[Path]) -> None:
        """Attach the adapter checkpoints in ``paths`` (hooks on the top-L attention layers).

        An adapter trained on another base model is refused: its prompts live in that model's space.
        """
        for path in paths:
            ckpt = AdapterCheckpoint.load(Path(path))
            if ckpt.model_name != self.name:
                raise ValueError(f"adapter {path} was trained on {ckpt.model_name!r}, not {self.name!r}")
            self.attach_adapter(ckpt.module())

    def attach_adapter(self, adapter: KnowledgeAdapter) -> None:
        """Add ``adapter`` (frozen, on this model's device), creating the bank for its layer count."""
        if self.adapter_bank is None:
            self.adapter_bank = AdapterBank.for_model(self.model, n_layers=adapter.n_layers)
        adapter.to(self.device).requires_grad_(False)
        with self._lock:
            self.adapter_bank.add(adapter)

    def row_adapters(self, adapter: str | Sequence[str | None] | None, n: int) -> list[str | None]:
        """One resolved adapter name (None = base) per row: a single name for all rows, or one per row."""
        if adapter is None or isinstance(adapter, str):
            return [self.resolve_adapter(adapter)] * n
        if len(adapter) != n:
            raise ValueError(f"{len(adapter)} adapters for {n} prompts")
        return [self.resolve_adapter(a) for a in adapter]

    def _selecting(self, rows: Sequence[str | None]):  # type: ignore[no-untyped-def]
        if self.adapter_bank is None or all(r is None for r in rows):
            return contextlib.nullcontext()
        return self.adapter_bank.selecting(rows)

    def logits(self, texts: Sequence[str], adapter: str | Sequence[str | None] | None = None) -> torch.Tensor:
        """(batch, tokens, vocab) logits of a right-padded batch, each row with its own adapter."""
        rows = self.row_adapters(adapter, len(texts))
        enc = self._encode(texts, "right")
        with self._lock, torch.inference_mode(), self._selecting(rows):
            return self.model(**enc, use_cache=False).logits

    # -- prompts -----------------------------------------------------------------------------------
    def chat_prompt(self, user: str, system: str | None = None) -> str:
        messages = ([{"role": "system", "content": system}] if system else []) + [
            {"role": "user", "content": user}]
        if self.tokenizer.chat_template:
            return self.tokenizer.apply_chat_template(messages, tokenize=False, add_generation_prompt=True)
        head = f"{system}\n\n" if system else ""
        return f"{head}User: {user}\nAssistant:"

    def _encode(self, texts: Sequence[str], padding_side: str) -> dict[str, torch.Tensor]:
        # padding_side per call, not on the shared tokenizer: requests encode from several threads.
        enc = self.tokenizer(list(texts), return_tensors="pt", padding=True, truncation=True,
                             max_length=self.max_input_tokens, add_special_tokens=False, padding_side=padding_side)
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
            if max(resolved) < n and (base := self._decoder_stack()) is not None:
                upto = max(resolved)
                int8 = self._feature_blocks(upto)
                if int8 is None:
                    by_layer = self._states_below_top(enc, base.layers[:upto])
                else:
                    # The int8 linears take each row alone (int8_blocks); zeros where a row is padding.
                    self._int8_rows.lengths = enc["attention_mask"].sum(dim=1).tolist()
                    try:
                        by_layer = zero_padding(self._states_below_top(enc, int8, as_float=True),
                                                enc["attention_mask"])
                    finally:
                        self._int8_rows.lengths = None
            else:
                by_layer = self.model(**enc, output_hidden_states=True, use_cache=False).hidden_states
        states = torch.stack([by_layer[layer] for layer in resolved])
        return HiddenStates(layers=resolved, states=states, mask=enc["attention_mask"])

    def _decoder_stack(self) -> torch.nn.Module | None:
        """The Llama-family decoder (embeddings, rotary table, layer list), if the model has that shape."""
        base = getattr(self.model, "model", None)
        if all(hasattr(base, a) for a in ("embed_tokens", "rotary_emb", "layers", "config")):
            return base
        return None

    def _states_below_top(self, enc: dict[str, torch.Tensor], blocks: Sequence[torch.nn.Module],
                          as_float: bool = False) -> list[torch.Tensor]:
        """Hidden states 0..k from running only ``blocks``, the first k (the model's, or their int8 copies,
        which run in float32 whatever the model's dtype: ``as_float``).

        The router reads layer n−L (6 of 30 here): the top blocks and the vocabulary projection
        would be most of the forward spent on nothing. The loop is the decoder's own forward,
        stopped early; a test holds it equal to the full model's ``output_hidden_states``.
        """
        from transformers.masking_utils import create_causal_mask

        base = self._decoder_stack()
        assert base is not None
        hidden = base.embed_tokens(enc["input_ids"])
        if as_float:
            hidden = hidden.float()
        position_ids = torch.arange(hidden.shape[1], device=hidden.device).unsqueeze(0)
        mask = create_causal_mask(config=base.config, inputs_embeds=hidden, attention_mask=enc["attention_mask"],
                                  cache=None, position_ids=position_ids)
        rotary = base.rotary_emb(hidden, position_ids=position_ids)
        states = [hidden]
        for block in blocks:
            hidden = block(hidden, attention_mask=mask, position_embeddings=rotary, position_ids=position_ids,
                           cache=None, use_cache=False)
            states.append(hidden)
        return states

    def prepare_features(self, layer: int) -> None:
        """Make the int8 copies for ``layer`` now (at start-up), not inside the first request that reads it."""
        with self._lock:
            self._feature_blocks(layer)

    def _feature_blocks(self, upto: int) -> list[torch.nn.Module] | None:
        """The int8 copies of the first ``upto`` blocks (made once, on first use), or None for the model's own.

        None unless ``feature_int8``, and for blocks at or above the first adapted layer: a copy would
        not carry the adapters' hooks. Called under ``self._lock``.
        """
        base = self._decoder_stack()
        first_adapted = self.adapter_bank.first_layer if self.adapter_bank is not None else self.num_layers
        if not self.feature_int8 or base is None or upto > first_adapted:
            return None
        for block in base.layers[len(self._int8_blocks):upto]:
            self._int8_blocks.append(int8_copy(block, self._int8_rows))
        return self._int8_blocks[:upto]

    # -- generation --------------------------------------------------------------------------------
    def generate(self, prompts: Sequence[str], max_new_tokens: int | None = None,
                 adapter: str | Sequence[str | None] | None = None, stop: Sequence[str] = ()) -> list[str]:
        """``adapter``: one name for every prompt, or one per prompt (a mixed batch, one forward a step)."""
        if not prompts:
            return []
        rows = self.row_adapters(adapter, len(prompts))
        if len(prompts) > 1 and not self.batched_generation_ok:
            # Correct answers before throughput: each prompt decodes alone (see ``native_bf16``).
            return [self.generate([p], max_new_tokens, a, stop)[0] for p, a in zip(prompts, rows, strict=True)]
        enc = self._encode(prompts, "left")
        budget = min(max_new_tokens or self.max_new_tokens, self.max_new_tokens)
        start = enc["input_ids"].shape[1]
        extra: dict = {}
        if stop:
            extra["stopping_criteria"] = StoppingCriteriaList([_StopWhenContains(self.tokenizer, start, stop)])
        if len(prompts) == 1 and self.prompt_lookup_tokens:
            # Prompt-lookup decoding: draft tokens are copied from n-grams already in the prompt and the
            # model verifies them in one forward. Greedy verification keeps the greedy output (16 of 16
            # Instruction Set decompositions identical; free text may take the other side of a bf16
            # near-tie, since verification sums in another order), and subtasks copy the few-shot
            # wording, so a decomposition takes ~1/3.4 of the time. transformers does this for one
            # sequence only; batched calls decode plainly.
            extra["prompt_lookup_num_tokens"] = self.prompt_lookup_tokens
        with self._lock, torch.inference_mode(), self._selecting(rows):
            out = self.model.generate(
                **enc, max_new_tokens=budget, do_sample=False, temperature=None, top_p=None, top_k=None,
                pad_token_id=self.tokenizer.pad_token_id, eos_token_id=self.tokenizer.eos_token_id, **extra)
        new_tokens = out[:, start:]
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
        """All candidates in ONE forward pass over [context, cand_1, …, cand_k] after the cached prefix.

        A 4-D attention mask lets each candidate see the prefix, the context and its own earlier tokens
        only, with position ids restarting after the context, so every candidate is scored exactly as if
        it ran alone (checked against separate runs in the tests), without copying the prefix's KV
        states once per candidate — 4x faster on the 21-API catalogue.
        """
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
            seen = past.get_seq_length() if past is not None else 0
            tokens, positions, allowed, starts = _packed_candidates(ctx_ids, cand_ids, seen)
            mask = torch.zeros(allowed.shape, dtype=self.dtype).masked_fill_(~allowed, torch.finfo(self.dtype).min)
            out = self.model(input_ids=tokens.to(self.device), position_ids=positions.to(self.device),
                             attention_mask=mask[None, None].to(self.device), cache=past, use_cache=past is not None)
            logp = torch.log_softmax(out.logits[0].float(), dim=-1)
            first = (logp[len(ctx_ids) - 1] if ctx_ids else torch.log_softmax(state[0][0].float(), dim=-1))
            scores = []
            for start, ids in zip(starts, cand_ids, strict=True):
                total = first[ids[0]]
                if len(ids) > 1:
                    rows = torch.arange(start, start + len(ids) - 1)
                    total = total + logp[rows, torch.tensor(ids[1:])].sum()
                scores.append(float(total))
        return scores

    def score_pairs(self, pairs: Sequence[tuple[str, str]]) -> list[float]:
        if not pairs:
            return []
        encoded = [(self._ids(ctx), self._ids(cont)) for ctx, cont in pairs]
        if any(not ctx or not cont for ctx, cont in encoded):
            raise ValueError("every pair needs a non-empty context and continuation")
        ids, mask = _right_padded([ctx + cont for ctx, cont in encoded], self.tokenizer.pad_token_id)
        with self._lock, torch.inference_mode():
            logits = self.model(input_ids=ids.to(self.device), attention_mask=mask.to(self.device),
                                use_cache=False).logits
        logp = torch.log_softmax(logits.float(), dim=-1)
        scores = []
        for row, (ctx, cont) in enumerate(encoded):
            positions = torch.arange(len(ctx) - 1, len(ctx) + len(cont) - 1)
            scores.append(float(logp[row, positions, torch.tensor(cont)].sum()))
        return scores


    def _contexts_state(self, contexts: tuple[str, ...]) -> _ContextBatch:
        """KV states of a left-padded batch of contexts, computed once per distinct set of contexts."""
        hit = self._contexts_cache.get(contexts)
        if hit is not None:
            self._contexts_cache.move_to_end(contexts)
            return hit
        rows = [self._ids(c) for c in contexts]
        if any(not r for r in rows):
            raise ValueError("every context must be non-empty")
        width = max(len(r) for r in rows)
        pad = self.tokenizer.pad_token_id
        ids = torch.tensor([[pad] * (width - len(r)) + r for r in rows])
        mask = torch.tensor([[0] * (width - len(r)) + [1] * len(r) for r in rows])
        positions = (mask.cumsum(dim=1) - 1).clamp(min=0)
        out = self.model(input_ids=ids.to(self.device), attention_mask=mask.to(self.device),
                         position_ids=positions.to(self.device), use_cache=True)
        state = _ContextBatch(cache=out.cache, mask=mask, lengths=mask.sum(dim=1),
                              last_logp=torch.log_softmax(out.logits[:, -1, :].float(), dim=-1))
        self._contexts_cache[contexts] = state
        while len(self._contexts_cache) > _PREFIX_CACHE_SIZE:
            self._contexts_cache.popitem(last=False)
        return state

    def score_continuation(self, contexts: Sequence[str], continuation: str) -> list[float]:
        if not contexts:
            return []
        cont = self._ids(continuation)
        if not cont:
            raise ValueError("the continuation must be non-empty")
        with self._lock, torch.inference_mode():
            state = self._contexts_state(tuple(contexts))
            batch = len(contexts)
            total = state.last_logp[:, cont[0]].clone()
            if len(cont) > 1:
                past = copy.deepcopy(state.cache)
                tokens = torch.tensor([cont[:-1]]).expand(batch, -1)
                mask = torch.cat([state.mask, torch.ones(batch, len(cont) - 1, dtype=torch.long)], dim=1)
                positions = state.lengths[:, None] + torch.arange(len(cont) - 1)[None, :]
                out = self.model(input_ids=tokens.to(self.device), attention_mask=mask.to(self.device),
                                 position_ids=positions.to(self.device), cache=past, use_cache=True)
                logp = torch.log_softmax(out.logits.float(), dim=-1)
                total = total + logp.gather(-1, torch.tensor([cont[1:]]).expand(batch, -1)[..., None]
                                            ).squeeze(-1).sum(dim=1)
        return [float(x) for x in total]


@dataclass(frozen=True)
class _ContextBatch:
    """Cached states of a left-padded batch of contexts (see ``score_continuation``)."""

    cache: object
    mask: torch.Tensor
    lengths: torch.Tensor
    last_logp: torch.Tensor


def resolve_dtype(dtype: str, device: torch.device) -> str:
    """``dtype`` as named, or for "auto" bfloat16 where it is native (``native_bf16``) and float32 elsewhere.

    Why: emulated bf16 is the slow path. On an AVX2-only EPYC a /plan took 24 s in bf16 and 3.8 s in
    float32 (same three requests, one thread); on the AMX machine bf16 was ~2.3x faster than float32.
    """
    if dtype == "auto":
        return "bfloat16" if native_bf16(device) else "float32"
    if dtype not in _DTYPES:
        raise ValueError(f"dtype {dtype!r} is not one of auto, {', '.join(_DTYPES)}")
    return dtype


def resolve_feature_quantization(mode: str, dtype: torch.dtype, device: torch.device) -> bool:
    """Whether the router's feature forward (the blocks below layer n−L) runs on int8 weight copies.

    Why: that forward reads a few tokens, so it is bound by reading the float32 weights, not by
    arithmetic. On the AVX2-only EPYC with one thread, int8 copies of the 6 blocks took a feature
    forward from 38.6 to 20.6 ms p50 (pooled features at cosine 0.997 to float32's, mean of 1,111
    texts), and /route over HTTP from 50.0 to 31.9 ms p50 in back-to-back runs (docs/benchmarks.md).
    The copies run in float32 from a float32 copy of each block, so a bf16 model's features are the
    float32 model's up to bf16 rounding, which the int8 steps swamp. So a router or live head trained on
    one CPU serves the same features on another, whichever dtype ``auto`` picked there. Read with the
    int8-trained live head, bf16 features had turned "Back off 2 newtons." into increase_force (a test).
    "auto": int8 on any CPU, none on a GPU; "int8" needs a CPU.
    """
    if mode not in ("auto", "none", "int8"):
        raise ValueError(f"feature_quantization {mode!r} is not one of auto, none, int8")
    if mode == "auto":
        return device.type == "cpu"
    if mode == "int8" and device.type != "cpu":
        raise ValueError("feature_quantization int8 runs on a CPU (set device=cpu)")
    return mode == "int8"


def native_bf16(device: torch.device) -> bool:
    """Whether bf16 runs natively here (a GPU, or a CPU with AVX512-BF16 or AMX-BF16).

    Why: on a CPU without it (an AVX2-only AMD EPYC, seen 2026-12-18) torch emulates bf16, and batched
    greedy generation with left padding garbled the padded rows ("capital of France" -> "L'Etoile, la
    Marseillaise") while each prompt alone was right (tests/server/test_embedded_model.py); the same
    symptom SDPA had shown on the AVX-512 machine. Where this is False, ``generate`` decodes rows one by one.
    """
    if device.type != "cpu":
        return True
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as f:
            flags = next((line for line in f if line.startswith("flags")), "")
    except OSError:
        return False
    return any(flag in flags.split() for flag in ("avx512_bf16", "amx_bf16"))


class _StopWhenContains(StoppingCriteria):
    """Stops a row once its new text contains a stop string: unlike a suffix match, this also holds
    when assisted decoding accepts several tokens at once and the stop string lands mid-step."""

    def __init__(self, tokenizer: object, start: int, stop: Sequence[str]) -> None:
        self.tokenizer, self.start, self.stop = tokenizer, start, tuple(stop)

    def __call__(self, input_ids: torch.Tensor, scores: torch.Tensor, **kwargs: object) -> torch.Tensor:
        texts = self.tokenizer.batch_decode(input_ids[:, self.start:], skip_special_tokens=True)  # type: ignore[attr-defined]
        return torch.tensor([any(s in t for s in self.stop) for t in texts], dtype=torch.bool,
                            device=input_ids.device)


def _right_padded(rows: list[list[int]], pad: int) -> tuple[torch.Tensor, torch.Tensor]:
    """(ids, mask) of a right-padded batch."""
    width = max(len(r) for r in rows)
    ids = torch.full((len(rows), width), pad, dtype=torch.long)
    mask = torch.zeros((len(rows), width), dtype=torch.long)
    for i, r in enumerate(rows):
        ids[i, : len(r)] = torch.tensor(r)
        mask[i, : len(r)] = 1
    return ids, mask


def _packed_candidates(ctx_ids: list[int], cand_ids: list[list[int]], seen: int
                       ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, list[int]]:
    """Token ids (1, Q), position ids (1, Q), the (Q, seen + Q) boolean attention pattern, and where each
    candidate starts in the packed sequence [context, cand_1, …, cand_k] that follows ``seen`` cached tokens."""
    n_ctx = len(ctx_ids)
    flat, positions, starts = list(ctx_ids), list(range(seen, seen + n_ctx)), []
    for ids in cand_ids:
        starts.append(len(flat))
        flat.extend(ids)
        positions.extend(range(seen + n_ctx, seen + n_ctx + len(ids)))
    q = len(flat)
    causal = torch.ones(q, q, dtype=torch.bool).tril()
    own_block = torch.zeros(q, q, dtype=torch.bool)
    own_block[:, :n_ctx] = True  # everyone sees the context
    for start, ids in zip(starts, cand_ids, strict=True):
        own_block[start:start + len(ids), start:start + len(ids)] = True
    allowed = torch.cat([torch.ones(q, seen, dtype=torch.bool), causal & own_block], dim=1)
    return torch.tensor([flat]), torch.tensor([positions]), allowed, starts
