"""``uspilot train direct-router``: the direct fine-tune baseline (LoRA) on the Question Set's router split.

The same 1,200-row router split as the hidden-state router, the same 90/10 train/held-out cut (seeded),
texts cut to the same ``MAX_CHARS``. LoRA (rank 8 on the q/v/o and down projections of the top 6
of 30 layers) trains in float32 with AdamW for ``epochs`` passes; on 2 CPU cores one epoch takes a few
minutes, which is the budget for a baseline. Length-sorted batches keep padding small.
"""

from __future__ import annotations

import json
import random
import time
from pathlib import Path

import torch
from rich.progress import track

from server.router.direct_finetune import (
    LORA_TARGETS,
    TOP_LAYERS,
    DirectCheckpoint,
    DirectFinetuneRouter,
    class_token_ids,
    last_logits,
    load_lora_model,
)
from server.router.hidden_state import CLASSES, MAX_CHARS

RANK = 8
ALPHA = 16


def router_split(rows: list[dict], seed: int) -> tuple[list[dict], list[dict]]:
    """(train, held-out) of the router split, cut exactly as ``server.train.router.train_router`` cuts it."""
    rng = random.Random(seed)
    router_rows = [r for r in rows if r["split"] == "router_train"]
    rng.shuffle(router_rows)
    n_cal = max(len(router_rows) // 10, len(CLASSES))
    return router_rows[n_cal:], router_rows[:n_cal]


def train_direct_router(model_dir: Path, model_name: str, rows: list[dict], *, seed: int = 0, epochs: int = 1,
                        lr: float = 5e-4, batch_size: int = 16, out: Path | None = None,
                        progress: bool = True) -> DirectCheckpoint:
    from transformers import AutoTokenizer

    torch.manual_seed(seed)
    train, held = router_split(rows, seed)
    tokenizer = AutoTokenizer.from_pretrained(model_dir)
    tokenizer.padding_side = "right"
    ids = torch.tensor(class_token_ids(tokenizer))
    from transformers import AutoConfig

    n_layers = int(AutoConfig.from_pretrained(model_dir).num_hidden_layers)
    layers = tuple(range(n_layers - TOP_LAYERS, n_layers))
    model = load_lora_model(model_dir, rank=RANK, alpha=ALPHA, targets=LORA_TARGETS, layers=layers,
                            dtype=torch.float32)
    params = [p for p in model.parameters() if p.requires_grad]
    opt = torch.optim.AdamW(params, lr=lr, weight_decay=0.0)
    texts = [r["instruction"][:MAX_CHARS] for r in train]
    labels = torch.tensor([CLASSES.index(r["class"]) for r in train])
    order = sorted(range(len(texts)), key=lambda i: len(texts[i]))
    batches = [order[k:k + batch_size] for k in range(0, len(order), batch_size)]
    t0 = time.perf_counter()
    losses = []
    model.train()
    for epoch in range(epochs):
        random.Random(seed + epoch).shuffle(batches)
        steps = track(batches, description=f"direct fine-tune, epoch {epoch + 1}") if progress else batches
        for batch in steps:
            opt.zero_grad()
            logits = last_logits(model, tokenizer, [texts[i] for i in batch])
            loss = torch.nn.functional.cross_entropy(logits, ids[labels[batch]])  # the class word, full vocabulary
            loss.backward()
            opt.step()
            losses.append(round(float(loss.detach()), 4))
    train_s = time.perf_counter() - t0
    state = {k: v.detach().clone() for k, v in model.state_dict().items() if "lora_" in k}
    ckpt = DirectCheckpoint(model_name=model_name, rank=RANK, alpha=ALPHA, targets=LORA_TARGETS, layers=layers, state_dict=state,
                            metrics={})
    scorer = DirectFinetuneRouter(model_dir, ckpt)
    pred = scorer.classify([r["instruction"] for r in held])
    ckpt.metrics = {"seed": seed, "epochs": epochs, "lr": lr, "batch_size": batch_size, "rank": RANK,
                    "n_train": len(train), "n_heldout": len(held), "train_seconds": round(train_s, 1),
                    "trainable_params": sum(p.numel() for p in params),
                    "heldout_accuracy": round(sum(p == r["class"] for p, r in zip(pred, held, strict=True))
                                              / len(held), 4),
                    "loss_first": losses[:5], "loss_last": losses[-5:]}
    if out is not None:
        ckpt.save(out)
        out.with_suffix(".metrics.json").write_text(json.dumps(ckpt.metrics, indent=2) + "\n")
    return ckpt
