"""LLaMA-Adapter (Zhang et al. 2023) on a Llama-family model, with a different adapter per batch row.

Each adapter holds, for each of the top L decoder layers, a learned prompt P_l (adapter_len × hidden)
and a gate g_l (one per query head, initialised to zero). In layer l the prompt's keys and values come
from the layer's own frozen k/v projections; every token's query attends to them separately from the
sequence (no RoPE on the prompt, as in the paper), and the result is scaled by the gate and added to the
attention output before nothing else changes:

    attn_l(x) = o_proj(softmax(Q K_x^T) V_x) + o_proj(g_l · softmax(Q K_P^T / √d) V_P)

With g_l = 0 the second term is exactly zero, so an untrained adapter leaves the model bit-for-bit
unchanged (the paper's zero-init gating; a test holds the logits ``torch.equal``).

Why not peft's ``AdaptionPromptConfig``: it works with this transformers version and with grouped-query
attention (9 query / 3 KV heads: we checked; its zero-gate logits equal the base model's), but it keeps
ONE active adapter per model and switches by swapping modules (``set_adapter``). The paper's dynamic
routing (its P_l equation) picks the adapter per request, and a batch of mixed requests must run in one
forward pass; switching a shared model's active adapter between concurrent requests would also leak
one request's adapter into another's. Here the adapter of each row is an index chosen per forward
(:meth:`AdapterBank.selecting`), the base model's rows are left untouched, and the math follows peft's
(and the paper's) formulation, so a test can hold one against the other. peft stays a dev dependency
for that test.
"""

from __future__ import annotations

import contextlib
import math
import threading
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from torch import nn

#: Checkpoints shipped with the package (``uspilot train adapter NAME`` writes them here).
SHIPPED_DIR = Path(__file__).resolve().parent / "weights"

#: The paper's defaults scaled to the 135M model: 10 prompt tokens in the top 24 of 30 layers
#: (the router reads layer n-L = 6, where the adapters begin).
DEFAULT_ADAPTER_LEN = 10
DEFAULT_LAYERS = 24


class KnowledgeAdapter(nn.Module):
    """One adapter's parameters: prompts (L, len, hidden) and per-head gates (L, heads), zero gates."""

    def __init__(self, name: str, *, n_layers: int, adapter_len: int, hidden_size: int, n_heads: int,
                 seed: int = 0) -> None:
        super().__init__()
        self.name = name
        gen = torch.Generator().manual_seed(seed)
        # Standard-normal prompts, as the official code's nn.Embedding init (and peft) use; the zero gate
        # makes their scale irrelevant at the start.
        self.prompt = nn.Parameter(torch.randn(n_layers, adapter_len, hidden_size, generator=gen))
        self.gate = nn.Parameter(torch.zeros(n_layers, n_heads))

    @property
    def n_layers(self) -> int:
        return int(self.prompt.shape[0])

    @property
    def adapter_len(self) -> int:
        return int(self.prompt.shape[1])


@dataclass
class AdapterCheckpoint:
    """What a ``.pt`` file holds: the adapter's tensors, its shape and the base model it was trained on."""

    name: str
    model_name: str
    prompt: torch.Tensor
    gate: torch.Tensor
    metrics: dict[str, Any] = field(default_factory=dict)

    @classmethod
    def of(cls, adapter: KnowledgeAdapter, model_name: str, metrics: dict[str, Any] | None = None) -> AdapterCheckpoint:
        return cls(name=adapter.name, model_name=model_name, prompt=adapter.prompt.detach().clone(),
                   gate=adapter.gate.detach().clone(), metrics=dict(metrics or {}))

    def save(self, path: Path) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        torch.save({"format": 1, "name": self.name, "model_name": self.model_name, "prompt": self.prompt,
                    "gate": self.gate, "metrics": self.metrics}, path)

    @classmethod
    def load(cls, path: Path) -> AdapterCheckpoint:
        raw = torch.load(path, map_location="cpu", weights_only=True)
        if raw.get("format") != 1:
            raise ValueError(f"{path} is not an adapter checkpoint (format {raw.get('format')!r})")
        return cls(name=raw["name"], model_name=raw["model_name"], prompt=raw["prompt"], gate=raw["gate"],
                   metrics=raw.get("metrics", {}))

    def module(self) -> KnowledgeAdapter:
        n_layers, adapter_len, hidden = self.prompt.shape
        adapter = KnowledgeAdapter(self.name, n_layers=n_layers, adapter_len=adapter_len, hidden_size=hidden,
                                   n_heads=int(self.gate.shape[1]))
        with torch.no_grad():
            adapter.prompt.copy_(self.prompt)
            adapter.gate.copy_(self.gate)
        return adapter


def shipped_adapters(directory: Path = SHIPPED_DIR) -> list[Path]:
    """The adapter checkpoints in ``directory`` (``qa.pt``, ``robot.pt``), sorted by name."""
    return sorted(directory.glob("*.pt")) if directory.is_dir() else []


class AdapterBank(nn.Module):
    """The adapters attached to one model, applied per batch row by forward hooks on the top-L attentions.

    Which adapter each row uses is set for the duration of a forward (or a whole ``generate``) with
    :meth:`selecting`; outside it (and for rows naming the base model) the hooks do nothing at all.
    The selection is thread-local, so a thread that did not select sees the base model.
    """

    def __init__(self, decoder_layers: Sequence[nn.Module], *, n_layers: int, n_heads: int, n_kv_heads: int,
                 head_dim: int) -> None:
        super().__init__()
        if not 0 < n_layers <= len(decoder_layers):
            raise ValueError(f"adapter layers must lie in 1..{len(decoder_layers)}, got {n_layers}")
        self.n_layers, self.n_heads, self.n_kv_heads, self.head_dim = n_layers, n_heads, n_kv_heads, head_dim
        self.first_layer = len(decoder_layers) - n_layers
        self.adapters = nn.ModuleDict()
        self._local = threading.local()
        self._hooks = [layer.self_attn.register_forward_hook(self._hook(k), with_kwargs=True)
                       for k, layer in enumerate(decoder_layers[self.first_layer:])]

    @classmethod
    def for_model(cls, model: nn.Module, n_layers: int = DEFAULT_LAYERS) -> AdapterBank:
        cfg = model.config
        heads = int(cfg.num_attention_heads)
        head_dim = int(getattr(cfg, "head_dim", None) or cfg.hidden_size // heads)
        return cls(model.model.layers, n_layers=n_layers, n_heads=heads,
                   n_kv_heads=int(getattr(cfg, "num_key_value_heads", heads)), head_dim=head_dim)

    # -- adapters ----------------------------------------------------------------------------------
    @property
    def names(self) -> tuple[str, ...]:
        return tuple(self.adapters.keys())

    def add(self, adapter: KnowledgeAdapter) -> None:
        if adapter.name in ("base", ""):
            raise ValueError("'base' names the model without adapter")
        if adapter.n_layers != self.n_layers or adapter.gate.shape[1] != self.n_heads:
            raise ValueError(f"adapter {adapter.name!r} has {adapter.n_layers} layers × {adapter.gate.shape[1]} heads; "
                             f"this model takes {self.n_layers} × {self.n_heads}")
        self.adapters[adapter.name] = adapter

    def new(self, name: str, adapter_len: int = DEFAULT_ADAPTER_LEN, seed: int = 0, hidden_size: int | None = None
            ) -> KnowledgeAdapter:
        """A fresh (zero-gated) adapter added to the bank."""
        hidden = hidden_size or self.n_heads * self.head_dim
        adapter = KnowledgeAdapter(name, n_layers=self.n_layers, adapter_len=adapter_len, hidden_size=hidden,
                                   n_heads=self.n_heads, seed=seed)
        self.add(adapter)
        return adapter

    def remove(self, name: str) -> None:
        del self.adapters[name]

    def detach_hooks(self) -> None:
        for h in self._hooks:
            h.remove()
        self._hooks = []

    # -- selection ---------------------------------------------------------------------------------
    @contextlib.contextmanager
    def selecting(self, rows: Sequence[str | None]) -> Iterator[None]:
        """Run the forwards inside with adapter ``rows[i]`` on batch row i (None / "base": no adapter)."""
        names = [None if r in (None, "base") else r for r in rows]
        unknown = sorted({n for n in names if n is not None and n not in self.adapters})
        if unknown:
            raise KeyError(f"adapters not loaded: {unknown}")
        previous = getattr(self._local, "rows", None)
        self._local.rows = names if any(n is not None for n in names) else None
        try:
            yield
        finally:
            self._local.rows = previous

    # -- the hook ----------------------------------------------------------------------------------
    def _hook(self, k: int):  # type: ignore[no-untyped-def]
        def hook(attn: nn.Module, args: tuple, kwargs: dict, output: tuple) -> tuple | None:
            rows = getattr(self._local, "rows", None)
            if rows is None:
                return None
            hidden = kwargs["hidden_states"] if "hidden_states" in kwargs else args[0]
            cos, sin = kwargs["position_embeddings"] if "position_embeddings" in kwargs else args[1]
            return (self._apply(attn, k, rows, hidden, cos, sin, output[0]), *output[1:])
        return hook

    def _apply(self, attn: nn.Module, k: int, rows: Sequence[str | None], hidden: torch.Tensor,
               cos: torch.Tensor, sin: torch.Tensor, out: torch.Tensor) -> torch.Tensor:
        from transformers.models.llama.modeling_llama import apply_rotary_pos_emb

        if len(rows) != hidden.shape[0]:
            raise ValueError(f"{len(rows)} adapter selections for a batch of {hidden.shape[0]}")
        active = [i for i, r in enumerate(rows) if r is not None]
        idx = torch.tensor(active, device=hidden.device)
        dtype = hidden.dtype
        # (R, len, hidden): the P_l of each adapted row, gathered in one go (mixed adapters, one pass).
        prompts = torch.stack([self.adapters[rows[i]].prompt[k] for i in active]).to(dtype)
        gates = torch.stack([self.adapters[rows[i]].gate[k] for i in active]).to(dtype)
        x = hidden.index_select(0, idx)
        n_rows, q_len, _ = x.shape
        q = attn.q_proj(x).view(n_rows, q_len, self.n_heads, self.head_dim).transpose(1, 2)
        if cos.shape[0] > 1:
            cos, sin = cos.index_select(0, idx), sin.index_select(0, idx)
        q, _ = apply_rotary_pos_emb(q, q, cos, sin)
        a_len = prompts.shape[1]
        key = attn.k_proj(prompts).view(n_rows, a_len, self.n_kv_heads, self.head_dim).transpose(1, 2)
        value = attn.v_proj(prompts).view(n_rows, a_len, self.n_kv_heads, self.head_dim).transpose(1, 2)
        groups = self.n_heads // self.n_kv_heads  # grouped-query attention: each KV head serves `groups` queries
        key = key.repeat_interleave(groups, dim=1)
        value = value.repeat_interleave(groups, dim=1)
        scores = torch.matmul(q, key.transpose(2, 3)) / math.sqrt(self.head_dim)
        weights = torch.softmax(scores, dim=-1, dtype=torch.float32).to(dtype) * gates[:, :, None, None]
        delta = torch.matmul(weights, value).transpose(1, 2).reshape(n_rows, q_len, self.n_heads * self.head_dim)
        delta = attn.o_proj(delta)
        return out.index_add(0, idx, delta.to(out.dtype))
