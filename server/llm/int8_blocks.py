"""int8 copies of decoder blocks whose rows stay independent inside a batch.

Dynamic int8 quantisation (``torch.ao.quantization.quantize_dynamic``) gives each input tensor one
scale, so in a padded batch a row's features would depend on its neighbours and their padding. Running
the rows one at a time keeps them apart but loses what batching buys on a CPU: the norms, rotary
embeddings and the decoder's Python run once per batch instead of once per row (with 16 concurrent
clients, /route fell from ~110 to ~36 requests/s). So the quantised linears and the attention run per
row, each on that row's unpadded tokens, exactly as alone; the norms, activations and residuals, which
treat each token by itself, run batched. (Attention runs per row too: batched, its float sums come out
in another order, and the next int8 rounding turns those last-bit differences into visible ones.)
"""

from __future__ import annotations

import copy
import warnings
from collections.abc import Sequence

import torch
from torch.ao.nn.quantized.dynamic import Linear as DynamicInt8Linear


class RowLengths:
    """The unpadded length of each row of the batch now running (set around each forward, under the
    model's lock); None outside a forward, where every input is taken whole."""

    def __init__(self) -> None:
        self.lengths: list[int] | None = None


class PerRowLinear(torch.nn.Module):
    """A dynamic int8 linear applied to each row's unpadded tokens alone; padded positions get zeros.

    A row of a right-padded batch thus sees the same input scale, and gives the same output, as it
    would in a batch of one.
    """

    def __init__(self, linear: DynamicInt8Linear, rows: RowLengths) -> None:
        super().__init__()
        self.linear = linear
        self.rows = rows

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        lengths = self.rows.lengths
        if lengths is None or x.dim() != 3 or (len(lengths) == 1 and lengths[0] == x.shape[1]):
            return self.linear(x)
        out = x.new_zeros(*x.shape[:-1], self.linear.out_features)
        for row, length in enumerate(lengths):
            out[row, :length] = self.linear(x[row:row + 1, :length])[0]
        return out


class PerRowAttention(torch.nn.Module):
    """A decoder block's self-attention run on each row's unpadded tokens alone (with its slice of
    the mask and of the rotary table); padded positions get zeros."""

    def __init__(self, attention: torch.nn.Module, rows: RowLengths) -> None:
        super().__init__()
        self.attention = attention
        self.rows = rows

    def forward(self, hidden_states: torch.Tensor, attention_mask: torch.Tensor | None = None,
                position_embeddings: tuple[torch.Tensor, torch.Tensor] | None = None,
                **kwargs: object) -> tuple[torch.Tensor, None]:
        lengths = self.rows.lengths
        if lengths is None or (len(lengths) == 1 and lengths[0] == hidden_states.shape[1]):
            return self.attention(hidden_states, attention_mask=attention_mask,
                                  position_embeddings=position_embeddings, **kwargs)
        self.rows.lengths = None  # the linears inside see one whole row
        try:
            out = torch.zeros_like(hidden_states)
            for row, length in enumerate(lengths):
                mask = None if attention_mask is None else attention_mask[row:row + 1, :, :length, :length]
                rotary = None if position_embeddings is None else tuple(
                    p[:, :length] if p.shape[0] == 1 else p[row:row + 1, :length] for p in position_embeddings)
                extra = {k: v[:, :length] if k == "position_ids" and isinstance(v, torch.Tensor) else v
                         for k, v in kwargs.items()}
                out[row, :length] = self.attention(hidden_states[row:row + 1, :length], attention_mask=mask,
                                                   position_embeddings=rotary, **extra)[0][0]
        finally:
            self.rows.lengths = lengths
        return out, None


def int8_copy(block: torch.nn.Module, rows: RowLengths) -> torch.nn.Module:
    """A float32 copy of a Llama-family decoder ``block`` with every ``nn.Linear`` dynamically quantised
    to int8, its attention and its other linears taken row by row.

    torch marks its quantised-tensor API deprecated (pytorch#184982) and warns on each copy; torch is
    pinned (2.13.0) and a test holds the path working, so the warning is silenced here.
    """
    from torch.ao.quantization import quantize_dynamic

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", (UserWarning, DeprecationWarning))
        quantized = quantize_dynamic(copy.deepcopy(block).float(), {torch.nn.Linear}, dtype=torch.qint8)
    quantized.self_attn = PerRowAttention(quantized.self_attn, rows)
    for name, module in list(quantized.named_modules()):
        if isinstance(module, DynamicInt8Linear) and ".self_attn." not in f".{name}":
            parent_name, _, child = name.rpartition(".")
            setattr(quantized.get_submodule(parent_name) if parent_name else quantized, child,
                    PerRowLinear(module, rows))
    return quantized


def zero_padding(states: Sequence[torch.Tensor], mask: torch.Tensor) -> list[torch.Tensor]:
    """Hidden states with the padded positions set to zero (what a row run alone and re-padded has)."""
    keep = mask[..., None].to(states[0].dtype)
    return [s * keep for s in states]
