"""The QA adapter's LoRA baseline (issue 5): peft LoRA of the same trainable size, on its own model copy.

The comparison the issue asks for is "the QA adapter versus a LoRA baseline of similar size". The
LLaMA-Adapter has 10 prompt vectors × 24 layers × 576 = 138,240 parameters (+ 216 gates). LoRA of
rank 3 on ``q_proj`` (576 → 576) and ``v_proj`` (576 → 192) of the same top 24 of 30 layers has
24 × 3 × ((576 + 576) + (576 + 192)) = 138,240: exactly the prompts' count.

Why a separate model copy: peft *injects* its LoRA layers into the module tree it is given. On the
shared backend that serves /route, /plan and /answer that would change every caller's model (and its
router hooks), so the baseline always runs on a second copy of the weights (:meth:`HFCausalLM.fresh_model`)
wrapped as its own backend (:meth:`HFCausalLM.with_model`). It is a benchmark baseline, not an
adapter /answer can select. Its checkpoint lives in ``weights/lora/``, out of reach of
:func:`~server.llm.adapters.module.shipped_adapters` (which loads LLaMA-Adapter checkpoints only).
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch
from torch import nn

from server.llm.adapters.module import DEFAULT_LAYERS, SHIPPED_DIR

if TYPE_CHECKING:
    from server.llm.hf_causal import HFCausalLM

#: The shipped QA LoRA baseline (``uspilot train adapter qa --kind lora`` writes it).
SHIPPED_LORA_DIR = SHIPPED_DIR / "lora"
SHIPPED_QA_LORA = SHIPPED_LORA_DIR / "qa.pt"
#: Its name as a QA method in the benchmarks (``run_qa`` scores every method whose name starts with "qa").
QA_LORA_METHOD = "qa-lora"
LORA_RANK = 3
#: alpha = 2 × rank (scale 2), the common default.
LORA_ALPHA = 6
LORA_TARGETS = ("q_proj", "v_proj")
#: A standard LoRA learning rate for a small model; not tuned (the adapter's 1e-2 is for its prompts).
LORA_LR = 2e-3
_FORMAT = "lora-1"


def lora_layers(n_layers: int, top: int = DEFAULT_LAYERS) -> tuple[int, ...]:
    """The top ``top`` decoder layers, the same ones the LLaMA-Adapter uses."""
    return tuple(range(n_layers - top, n_layers))


def inject_lora(model: nn.Module, *, rank: int = LORA_RANK, alpha: int = LORA_ALPHA,
                targets: Sequence[str] = LORA_TARGETS, layers: Sequence[int], seed: int = 0) -> nn.Module:
    """``model`` (a private copy!) with zero-effect LoRA layers injected in place; only they train.

    The A matrices draw from torch's global RNG (peft's Kaiming init), so ``seed`` fixes them; B starts
    at zero, so the injected model computes what the base model does until a step is taken. The LoRA
    weights are float32 whatever the model's dtype (peft casts the input to them and the result back)."""
    from peft import LoraConfig, inject_adapter_in_model

    config = LoraConfig(r=rank, lora_alpha=alpha, target_modules=list(targets), layers_to_transform=list(layers),
                        lora_dropout=0.0, bias="none")
    torch.manual_seed(seed)
    model = inject_adapter_in_model(config, model)
    for name, p in model.named_parameters():
        is_lora = "lora_" in name
        if is_lora and p.dtype != torch.float32:
            p.data = p.data.float()
        p.requires_grad_(is_lora)
    return model


def lora_parameters(model: nn.Module) -> list[nn.Parameter]:
    return [p for n, p in model.named_parameters() if "lora_" in n]


@dataclass
class LoraCheckpoint:
    """What a LoRA ``.pt`` holds: its configuration, the base model it was trained on, the LoRA tensors."""

    name: str
    model_name: str
    rank: int
    alpha: int
    targets: tuple[str, ...]
    layers: tuple[int, ...]
    state_dict: dict[str, torch.Tensor]
    metrics: dict[str, Any] = field(default_factory=dict)

    @classmethod
    def of(cls, model: nn.Module, name: str, model_name: str, *, rank: int, alpha: int, targets: Sequence[str],
           layers: Sequence[int], metrics: dict[str, Any] | None = None) -> LoraCheckpoint:
        from peft import get_peft_model_state_dict

        state = {k: v.detach().clone() for k, v in get_peft_model_state_dict(model).items()}
        return cls(name=name, model_name=model_name, rank=rank, alpha=alpha, targets=tuple(targets),
                   layers=tuple(layers), state_dict=state, metrics=dict(metrics or {}))

    @property
    def parameters(self) -> int:
        return sum(v.numel() for v in self.state_dict.values())

    def save(self, path: Path) -> None:
        """Written to a temporary file and renamed, so a reader never sees half a checkpoint."""
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(path.suffix + ".tmp")
        torch.save({"format": _FORMAT, **self.__dict__, "targets": list(self.targets), "layers": list(self.layers)},
                   tmp)
        os.replace(tmp, path)

    @classmethod
    def load(cls, path: Path) -> LoraCheckpoint:
        raw = torch.load(path, map_location="cpu", weights_only=True)
        if raw.pop("format", None) != _FORMAT:
            raise ValueError(f"{path} is not a LoRA checkpoint")
        raw["targets"], raw["layers"] = tuple(raw["targets"]), tuple(raw["layers"])
        return cls(**raw)

    def apply_to(self, model: nn.Module) -> nn.Module:
        """``model`` (a private copy) with this checkpoint's LoRA injected, loaded and frozen."""
        from peft import set_peft_model_state_dict

        model = inject_lora(model, rank=self.rank, alpha=self.alpha, targets=self.targets, layers=self.layers)
        result = set_peft_model_state_dict(model, self.state_dict)
        missing = [k for k in result.missing_keys if "lora_" in k]
        if missing or result.unexpected_keys:
            raise ValueError(f"LoRA checkpoint {self.name!r} does not fit: missing {missing[:3]}, "
                             f"unexpected {list(result.unexpected_keys)[:3]}")
        model.requires_grad_(False)
        return model.eval()


def lora_backend(llm: HFCausalLM, ckpt: LoraCheckpoint) -> HFCausalLM:
    """A backend over a fresh copy of ``llm``'s weights with ``ckpt``'s LoRA in it; ``llm`` is untouched."""
    if ckpt.model_name != llm.name:
        raise ValueError(f"LoRA {ckpt.name!r} was trained on {ckpt.model_name!r}, not {llm.name!r}")
    return llm.with_model(ckpt.apply_to(llm.fresh_model()))
