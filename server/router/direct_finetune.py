"""The paper's direct fine-tune baseline: the LLM itself, LoRA-tuned to emit the class word.

The prompt is ``"Request: {text}\\nCategory:"`` and the model learns to continue with `` general``,
`` medical`` or `` robot`` (one token each in SmolLM2's vocabulary), by the ordinary next-token loss
over the whole vocabulary. A request is classified by the likelihood of each class word after the
prompt. It runs on its own copy of the model (float32 for training, the backend's dtype for scoring),
so the LoRA layers never touch the shared model that serves /route and /plan.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import torch

from server.router.hidden_state import CLASSES, MAX_CHARS

METHOD = "direct-finetune-lora"
SHIPPED = Path(__file__).resolve().parent / "weights" / "smollm2_135m_direct_lora.pt"
CLASS_WORDS = {c: f" {c}" for c in CLASSES}
LORA_TARGETS = ("q_proj", "v_proj", "o_proj", "down_proj")
#: How many of the top layers are tuned (SmolLM2-135M has 30).
TOP_LAYERS = 6
SCORE_BATCH = 32


def prompt(text: str) -> str:
    return f"Request: {text.strip()[:MAX_CHARS]}\nCategory:"


@dataclass
class DirectCheckpoint:
    """The LoRA weights (only), their configuration, and the training metrics."""

    model_name: str
    rank: int
    alpha: int
    targets: tuple[str, ...]
    layers: tuple[int, ...]
    state_dict: dict
    metrics: dict

    def save(self, path: Path) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        torch.save({**self.__dict__, "targets": list(self.targets), "layers": list(self.layers)}, path)

    @classmethod
    def load(cls, path: Path) -> DirectCheckpoint:
        data = torch.load(path, map_location="cpu", weights_only=True)
        data["targets"], data["layers"] = tuple(data["targets"]), tuple(data["layers"])
        return cls(**data)


def load_lora_model(model_dir: Path, *, rank: int, alpha: int, targets: Sequence[str], layers: Sequence[int],
                    dtype: torch.dtype):  # type: ignore[no-untyped-def]
    """A fresh copy of the causal LM from ``model_dir`` with (zero-initialised) LoRA layers in ``layers``.

    Only the top layers carry LoRA: autograd then records nothing below them, so a training step costs
    a forward plus a backward through a few layers (the whole-model LoRA took 10-80 s a step here)."""
    from peft import LoraConfig, get_peft_model
    from transformers import AutoModelForCausalLM

    base = AutoModelForCausalLM.from_pretrained(model_dir, dtype=dtype, attn_implementation="eager")
    config = LoraConfig(r=rank, lora_alpha=alpha, target_modules=list(targets), layers_to_transform=list(layers),
                        lora_dropout=0.0, bias="none",
                        task_type="CAUSAL_LM")
    return get_peft_model(base, config)


def class_token_ids(tokenizer) -> list[int]:  # type: ignore[no-untyped-def]
    ids = []
    for word in CLASS_WORDS.values():
        toks = tokenizer(word, add_special_tokens=False).input_ids
        if len(toks) != 1:
            raise ValueError(f"class word {word!r} is {len(toks)} tokens in this vocabulary; the baseline needs one")
        ids.append(toks[0])
    return ids


def last_logits(model, tokenizer, texts: Sequence[str]) -> torch.Tensor:  # type: ignore[no-untyped-def]
    """(batch, vocab) next-token logits after each text's prompt (right padding, gathered at the last token)."""
    enc = tokenizer([prompt(t) for t in texts], return_tensors="pt", padding=True, add_special_tokens=False)
    logits = model(input_ids=enc["input_ids"], attention_mask=enc["attention_mask"], use_cache=False).logits
    last = enc["attention_mask"].sum(1) - 1
    return logits[torch.arange(len(texts)), last]


class DirectFinetuneRouter:
    """Classifies by log P(class word | prompt) under the LoRA-tuned model."""

    method = METHOD

    def __init__(self, model_dir: Path, checkpoint: DirectCheckpoint, dtype: torch.dtype = torch.bfloat16) -> None:
        from transformers import AutoTokenizer

        self.tokenizer = AutoTokenizer.from_pretrained(model_dir)
        self.tokenizer.padding_side = "right"
        self.model = load_lora_model(model_dir, rank=checkpoint.rank, alpha=checkpoint.alpha,
                                     targets=checkpoint.targets, layers=checkpoint.layers, dtype=dtype)
        missing = self.model.load_state_dict(checkpoint.state_dict, strict=False)
        if missing.unexpected_keys:
            raise ValueError(f"direct fine-tune checkpoint does not fit this model: {missing.unexpected_keys[:3]}")
        self.model.eval()
        self.ids = class_token_ids(self.tokenizer)

    def log_probs(self, texts: Sequence[str]) -> torch.Tensor:
        """(len(texts), 3) log-probabilities of the three class words (full-vocabulary softmax)."""
        out = []
        with torch.inference_mode():
            for i in range(0, len(texts), SCORE_BATCH):
                logits = last_logits(self.model, self.tokenizer, texts[i:i + SCORE_BATCH]).float()
                out.append(torch.log_softmax(logits, dim=-1)[:, self.ids])
        return torch.cat(out) if out else torch.empty(0, len(CLASSES))

    def classify(self, texts: Sequence[str]) -> list[str]:
        return [CLASSES[int(row.argmax())] for row in self.log_probs(texts)]
