"""``uspilot train adapter qa|robot``: a LLaMA-Adapter on the frozen embedded model.

* ``qa``: the project's ultrasound QA (data/questions/ultrasound_qa.jsonl), chat prompt → reference
  answer. A fixed-seed 10 % is held out (:func:`qa_split`) for the ROUGE-L comparison. MedQuAD
  (CC BY 4.0, derived weights may ship with attribution) would be allowed, but the CPU budget of one
  run (~15 min on a shared 2-core machine) is already spent on the project's own 646 training pairs.
* ``robot``: the Instruction Set's train split, request → the "Step 1. … Step N. Done" text, with the
  zero-shot :func:`~server.planner.subtasks.adapter_prompt` the planner uses when this adapter is on.

Only the prompts and gates train (138 k parameters an adapter); the loss counts the target tokens
only. Batches are drawn from length-sorted buckets so little compute goes to padding. A checkpoint is
written every ``checkpoint_every`` steps (atomically) and at the end, with a metrics JSON beside it.
"""

from __future__ import annotations

import json
import math
import os
import random
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import torch
from tqdm import tqdm

from server.llm.adapters.module import DEFAULT_ADAPTER_LEN, SHIPPED_DIR, AdapterCheckpoint
from server.llm.hf_causal import HFCausalLM
from server.planner.subtasks import STEP_OPENING, adapter_prompt

QA_DATA = Path("data/questions/ultrasound_qa.jsonl")
ROBOT_DATA = Path("data/instructions/instruction_set.jsonl")
#: The QA held-out share and the seed that draws it (shared by training and the benchmark).
QA_TEST_SHARE = 0.1
QA_SPLIT_SEED = 0
#: Steps per task that fit one run into ~10 min of a loaded 2-core CPU (~1 epoch of QA, ~0.2 of the
#: Instruction Set, whose step texts are formulaic).
DEFAULT_STEPS = {"qa": 80, "robot": 60}


@dataclass(frozen=True)
class AdapterTrainConfig:
    steps: int = 150
    batch_size: int = 8
    lr: float = 1e-2
    warmup: int = 10
    weight_decay: float = 0.02
    adapter_len: int = DEFAULT_ADAPTER_LEN
    layers: int = 24
    max_tokens: int = 160
    seed: int = 0
    checkpoint_every: int = 20


def _jsonl(path: Path) -> list[dict]:
    if not path.is_file():
        raise FileNotFoundError(f"{path} not found (run from the repository root, or build it with `uspilot data build`)")
    return [json.loads(line) for line in path.read_text(encoding="utf-8").split("\n") if line.strip()]


def qa_split(rows: Sequence[dict], seed: int = QA_SPLIT_SEED, share: float = QA_TEST_SHARE
             ) -> tuple[list[dict], list[dict]]:
    """(train, test) of the QA pairs: a fixed-seed shuffle, the last ``share`` held out."""
    order = list(range(len(rows)))
    random.Random(seed).shuffle(order)
    n_test = max(1, round(len(rows) * share))
    return [rows[i] for i in order[n_test:]], [rows[i] for i in order[:n_test]]


def qa_pairs(llm: HFCausalLM, rows: Sequence[dict]) -> list[tuple[str, str]]:
    """(prompt, target): the model's chat prompt and the answer closed by its end-of-turn token."""
    return [(llm.chat_prompt(r["question"].strip()), r["answer"].strip() + llm.tokenizer.eos_token) for r in rows]


def robot_pairs(rows: Sequence[dict]) -> list[tuple[str, str]]:
    """(prompt, target): the adapter prompt (ending in "Step 1.") and the rest of the step text."""
    out = []
    for r in rows:
        text = r["output"].strip()
        text = text.removeprefix(STEP_OPENING)
        out.append((adapter_prompt(r["instruction"]), text))
    return out


def load_task(llm: HFCausalLM, task: str, data: Path | None = None) -> tuple[list[tuple[str, str]], dict[str, Any]]:
    """Training pairs for ``task`` and a description of where they came from."""
    if task == "qa":
        rows = _jsonl(data or QA_DATA)
        train, test = qa_split(rows)
        return qa_pairs(llm, train), {"data": str(data or QA_DATA), "n_train": len(train), "n_test": len(test),
                                      "split_seed": QA_SPLIT_SEED}
    if task == "robot":
        rows = [r for r in _jsonl(data or ROBOT_DATA) if r.get("split") == "train"]
        return robot_pairs(rows), {"data": str(data or ROBOT_DATA), "n_train": len(rows), "split": "train"}
    raise ValueError(f"unknown adapter task {task!r}: choose qa or robot")


def _encode(llm: HFCausalLM, pairs: Sequence[tuple[str, str]], max_tokens: int) -> list[tuple[list[int], int]]:
    """(token ids, number of prompt tokens) per pair, cut to ``max_tokens`` (prompts are short)."""
    out = []
    for prompt, target in pairs:
        p = llm.tokenizer(prompt, add_special_tokens=False).input_ids
        t = llm.tokenizer(target, add_special_tokens=False).input_ids
        if len(p) >= max_tokens:  # no target token left: the loss would be NaN, not a number to train on
            raise ValueError(f"a prompt of {len(p)} tokens leaves no target within max_tokens={max_tokens}")
        out.append(((p + t)[:max_tokens], len(p)))
    return out


def _batches(encoded: list[tuple[list[int], int]], cfg: AdapterTrainConfig, rng: random.Random) -> list[list[int]]:
    """Index batches from length-sorted buckets, in random order (one epoch)."""
    order = sorted(range(len(encoded)), key=lambda i: (len(encoded[i][0]), rng.random()))
    batches = [order[k:k + cfg.batch_size] for k in range(0, len(order), cfg.batch_size)]
    rng.shuffle(batches)
    return batches


def _collate(encoded: list[tuple[list[int], int]], idx: Sequence[int], pad: int
             ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    width = max(len(encoded[i][0]) for i in idx)
    ids = torch.full((len(idx), width), pad, dtype=torch.long)
    mask = torch.zeros((len(idx), width), dtype=torch.long)
    labels = torch.full((len(idx), width), -100, dtype=torch.long)
    for row, i in enumerate(idx):
        tokens, n_prompt = encoded[i]
        ids[row, :len(tokens)] = torch.tensor(tokens)
        mask[row, :len(tokens)] = 1
        labels[row, n_prompt:len(tokens)] = torch.tensor(tokens[n_prompt:])
    return ids, mask, labels


def target_loss(model: torch.nn.Module, ids: torch.Tensor, mask: torch.Tensor, labels: torch.Tensor
                ) -> torch.Tensor:
    """Mean next-token cross-entropy of causal LM ``model`` on the target tokens (labels != -100).

    The vocabulary projection runs on the target positions only (it is a fifth of the model's work).
    """
    hidden = model.model(input_ids=ids, attention_mask=mask, use_cache=False).last_hidden_state
    shifted = labels[:, 1:]
    keep = shifted != -100
    logits = model.lm_head(hidden[:, :-1][keep])
    return torch.nn.functional.cross_entropy(logits.float(), shifted[keep])


def adapter_loss(llm: HFCausalLM, name: str, ids: torch.Tensor, mask: torch.Tensor, labels: torch.Tensor
                 ) -> torch.Tensor:
    """:func:`target_loss` with knowledge adapter ``name`` on every row."""
    assert llm.adapter_bank is not None
    with llm.adapter_bank.selecting([name] * ids.shape[0]):
        return target_loss(llm.model, ids, mask, labels)


def run_steps(encoded: list[tuple[list[int], int]], pad: int, params: Sequence[torch.nn.Parameter],
              loss_fn: Callable[[torch.Tensor, torch.Tensor, torch.Tensor], torch.Tensor],
              save: Callable[[dict[str, Any]], None], cfg: AdapterTrainConfig, metrics: dict[str, Any], *,
              desc: str, progress: bool = True) -> dict[str, Any]:
    """The one training loop of every adapter kind (LLaMA-Adapter, LoRA baseline): AdamW on ``params``
    with linear warm-up and cosine decay to a tenth, batches of length-sorted buckets in a ``cfg.seed``
    order, a checkpoint (``save(metrics)``) every ``cfg.checkpoint_every`` steps and at the end.

    Returns ``metrics`` completed with the loss curve and timings (the caller adds kind-specific ones
    and writes the metrics file)."""
    rng = random.Random(cfg.seed)
    opt = torch.optim.AdamW(params, lr=cfg.lr, weight_decay=cfg.weight_decay)

    def lr_at(step: int) -> float:  # linear warm-up, cosine decay to a tenth
        if step < cfg.warmup:
            return cfg.lr * (step + 1) / cfg.warmup
        progress_ = (step - cfg.warmup) / max(cfg.steps - cfg.warmup, 1)
        return cfg.lr * (0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * progress_)))

    queue: list[list[int]] = []
    losses: list[float] = []
    metrics = {**metrics, "config": asdict(cfg), "parameters": sum(p.numel() for p in params),
               "torch_threads": torch.get_num_threads()}
    t0 = time.perf_counter()
    bar = tqdm(range(cfg.steps), desc=desc, disable=not progress)
    for step in bar:
        if not queue:
            queue = _batches(encoded, cfg, rng)
        ids, mask, labels = _collate(encoded, queue.pop(), pad)
        for group in opt.param_groups:
            group["lr"] = lr_at(step)
        loss = loss_fn(ids, mask, labels)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
        bar.set_postfix(loss=f"{sum(losses[-10:]) / len(losses[-10:]):.3f}")
        if cfg.checkpoint_every and (step + 1) % cfg.checkpoint_every == 0 and step + 1 < cfg.steps:
            save({**metrics, "step": step + 1})
    for p in params:
        p.requires_grad_(False)
    window = max(1, min(10, len(losses)))
    metrics.update({
        "steps": cfg.steps, "epochs": round(cfg.steps * cfg.batch_size / max(len(encoded), 1), 2),
        "train_seconds": round(time.perf_counter() - t0, 1),
        "loss_first": round(sum(losses[:window]) / window, 4), "loss_last": round(sum(losses[-window:]) / window, 4),
        "loss_curve": [round(sum(losses[k:k + 10]) / len(losses[k:k + 10]), 4) for k in range(0, len(losses), 10)],
    })
    return metrics


def _save(adapter, llm: HFCausalLM, metrics: dict[str, Any], out: Path) -> None:  # type: ignore[no-untyped-def]
    tmp = out.with_suffix(".pt.tmp")
    AdapterCheckpoint.of(adapter, llm.name, metrics).save(tmp)
    os.replace(tmp, out)


def _write_metrics(metrics: dict[str, Any], out: Path) -> None:
    out.with_suffix(".metrics.json").write_text(json.dumps(metrics, indent=2) + "\n")


def train_adapter(llm: HFCausalLM, task: str, *, cfg: AdapterTrainConfig | None = None, data: Path | None = None,
                  out: Path | None = None, progress: bool = True) -> dict[str, Any]:
    """Train adapter ``task`` on ``llm`` (frozen); returns the metrics (also written beside ``out``)."""
    cfg = cfg or AdapterTrainConfig()
    out = out or SHIPPED_DIR / f"{task}.pt"
    random.seed(cfg.seed)
    torch.manual_seed(cfg.seed)
    pairs, source = load_task(llm, task, data)
    encoded = _encode(llm, pairs, cfg.max_tokens)
    if llm.adapter_bank is not None and task in llm.adapter_bank.names:
        llm.adapter_bank.remove(task)  # retraining replaces the loaded copy
    from server.llm.adapters.module import AdapterBank, KnowledgeAdapter

    if llm.adapter_bank is None:
        llm.adapter_bank = AdapterBank.for_model(llm.model, n_layers=cfg.layers)
    bank = llm.adapter_bank
    adapter = KnowledgeAdapter(task, n_layers=bank.n_layers, adapter_len=cfg.adapter_len, hidden_size=llm.hidden_size,
                               n_heads=bank.n_heads, seed=cfg.seed)
    bank.add(adapter)
    for p in llm.model.parameters():
        p.requires_grad_(False)
    metrics = run_steps(
        encoded, llm.tokenizer.pad_token_id, list(adapter.parameters()),
        lambda ids, mask, labels: adapter_loss(llm, task, ids, mask, labels),
        lambda m: _save(adapter, llm, m, out), cfg, {"task": task, **source, "model": llm.name},
        desc=f"adapter {task}", progress=progress)
    metrics["gate_mean_abs"] = round(float(adapter.gate.abs().mean()), 4)
    _save(adapter, llm, metrics, out)
    _write_metrics(metrics, out)
    return metrics


def train_lora(llm: HFCausalLM, task: str = "qa", *, cfg: AdapterTrainConfig | None = None, data: Path | None = None,
               out: Path | None = None, progress: bool = True) -> dict[str, Any]:
    """The LoRA baseline of adapter ``task``: the same data, split, prompt, token cut, steps, batches (the
    same seed, so the same batch order), schedule and target-only loss as :func:`train_adapter`, on a
    fresh float32 copy of ``llm``'s weights (``llm`` itself is untouched); only the learning rate differs
    (``LORA_LR`` by default) and the training dtype (float32; the adapter trained in the backend's
    bf16). Rank 3 on q/v of the top ``cfg.layers`` layers: as many parameters as the adapter's prompts."""
    from server.llm.adapters.lora import (
        LORA_ALPHA,
        LORA_LR,
        LORA_RANK,
        LORA_TARGETS,
        SHIPPED_LORA_DIR,
        LoraCheckpoint,
        inject_lora,
        lora_layers,
        lora_parameters,
    )

    cfg = cfg or AdapterTrainConfig(steps=DEFAULT_STEPS.get(task, 150), lr=LORA_LR)
    out = out or SHIPPED_LORA_DIR / f"{task}.pt"
    random.seed(cfg.seed)
    torch.manual_seed(cfg.seed)
    pairs, source = load_task(llm, task, data)
    encoded = _encode(llm, pairs, cfg.max_tokens)
    layers = lora_layers(llm.num_layers, cfg.layers)
    shape = {"rank": LORA_RANK, "alpha": LORA_ALPHA, "targets": LORA_TARGETS, "layers": layers}
    # float32 for training (a bf16 step takes ~20× as long on this AVX2-only CPU); the checkpoint is
    # then served on a copy in the backend's dtype (bf16), as the QA adapter is.
    model = inject_lora(llm.fresh_model(torch.float32), **shape, seed=cfg.seed)
    name = f"{task}-lora"

    def save(m: dict[str, Any]) -> None:
        LoraCheckpoint.of(model, name, llm.name, **shape, metrics=m).save(out)

    metrics = run_steps(
        encoded, llm.tokenizer.pad_token_id, lora_parameters(model),
        lambda ids, mask, labels: target_loss(model, ids, mask, labels), save, cfg,
        {"task": task, "kind": "lora", **source, "model": llm.name, "train_dtype": "float32",
         "lora": {k: list(v) if isinstance(v, tuple) else v for k, v in shape.items()}},
        desc=f"lora {task}", progress=progress)
    save(metrics)
    _write_metrics(metrics, out)
    return metrics
