"""``uspilot train router``: the hidden-state MLP router on the Question Set's router split.

Features are computed once (the LLM is frozen), then the MLP trains for a few hundred steps with
AdamW. 10 % of the router split is held out; its accuracy is reported. The abstention threshold is
``--threshold`` (default 0.5: abstain when no class holds a majority). A threshold taken from the
held-out items themselves (their 2nd-percentile confidence, 0.9975) abstained on 10 % of the test
split and on half of the hand-written probes in data/probes/routing.jsonl, whose argmax was right: the
router split is easier than real requests, so a quantile of it is no calibration for them. Calibrating
on realistic held-out requests is left to the adapters issue; ``calibration_quantile`` reports the
quantile rule's value for comparison. Metrics on the test split go into the
checkpoint and a JSON file beside it.
"""

from __future__ import annotations

import json
import random
import time
from collections import Counter
from pathlib import Path

import torch
from rich.progress import track

from server.llm.base import LLMBackend, feature_precision
from server.router.hidden_state import CLASSES, MAX_CHARS, RouterCheckpoint, RouterMLP, router_features

ABSTAIN_QUANTILE = 0.02


def load_question_set(path: Path) -> list[dict]:
    if not path.is_file():
        raise FileNotFoundError(f"{path} not found: build it with `uspilot data build --shared ../shared/data`")
    return [json.loads(line) for line in path.read_text(encoding="utf-8").split("\n") if line.strip()]


def _per_class(gold: list[int], pred: list[int]) -> dict:
    out = {}
    for k, name in enumerate(CLASSES):
        tp = sum(g == p == k for g, p in zip(gold, pred, strict=True))
        npred, ngold = pred.count(k), gold.count(k)
        out[name] = {"precision": round(tp / npred, 4) if npred else 0.0,
                     "recall": round(tp / ngold, 4) if ngold else 0.0, "n": ngold}
    return out


def train_router(llm: LLMBackend, rows: list[dict], *, layer: int, seed: int = 0, epochs: int = 60,
                 lr: float = 1e-3, eval_limit: int = 3000, threshold: float = 0.5,
                 out: Path | None = None) -> RouterCheckpoint:
    rng = random.Random(seed)
    torch.manual_seed(seed)
    router_rows = [r for r in rows if r["split"] == "router_train"]
    rng.shuffle(router_rows)
    n_cal = max(len(router_rows) // 10, len(CLASSES))
    calib, train = router_rows[:n_cal], router_rows[n_cal:]
    test = [r for r in rows if r["split"] == "test"]
    if eval_limit and len(test) > eval_limit:
        test = rng.sample(test, eval_limit)

    def feats(items: list[dict], label: str) -> torch.Tensor:
        # Length-sorted batches waste little on padding; the order is restored afterwards.
        texts = [r["instruction"][:MAX_CHARS] for r in items]
        order = sorted(range(len(texts)), key=lambda i: len(texts[i]))
        batches = [[texts[i] for i in order[k:k + 32]] for k in range(0, len(order), 32)]
        sorted_feats = torch.cat([router_features(llm, b, layer)
                                  for b in track(batches, description=f"features {label}")])
        out = torch.empty_like(sorted_feats)
        out[torch.tensor(order)] = sorted_feats
        return out

    t0 = time.perf_counter()
    x_train, x_cal = feats(train, "train"), feats(calib, "calibration")
    y_train = torch.tensor([CLASSES.index(r["class"]) for r in train])
    y_cal = [CLASSES.index(r["class"]) for r in calib]
    mlp = RouterMLP(llm.hidden_size)
    opt = torch.optim.AdamW(mlp.parameters(), lr=lr, weight_decay=0.01)
    for _ in track(range(epochs), description="training"):
        mlp.train()
        for idx in torch.randperm(len(train)).split(64):
            opt.zero_grad()
            loss = torch.nn.functional.cross_entropy(mlp(x_train[idx]), y_train[idx])
            loss.backward()
            opt.step()
    mlp.eval()
    with torch.inference_mode():
        p_cal = torch.softmax(mlp(x_cal), dim=-1)
    quantile_rule = float(p_cal.max(dim=-1).values.quantile(ABSTAIN_QUANTILE))
    calib_accuracy = sum(int(p.argmax()) == g for p, g in zip(p_cal, y_cal, strict=True)) / len(y_cal)
    train_s = time.perf_counter() - t0

    x_test = feats(test, "test")
    gold = [CLASSES.index(r["class"]) for r in test]
    with torch.inference_mode():
        p_test = torch.softmax(mlp(x_test), dim=-1)
    pred = [int(p.argmax()) for p in p_test]
    accepted = [i for i, p in enumerate(p_test) if float(p.max()) >= threshold]
    metrics = {
        "layer": layer, "features": feature_precision(llm), "seed": seed, "epochs": epochs, "n_train": len(train),
        "n_calibration": len(calib),
        "n_test": len(test), "test_classes": dict(Counter(r["class"] for r in test)),
        "accuracy": round(sum(g == p for g, p in zip(gold, pred, strict=True)) / len(test), 4),
        "intent_accuracy": round(sum((g == 2) == (p == 2) for g, p in zip(gold, pred, strict=True)) / len(test), 4),
        "per_class": _per_class(gold, pred), "threshold": round(threshold, 4),
        "calibration_accuracy": round(calib_accuracy, 4), "calibration_quantile": round(quantile_rule, 4),
        "abstain_rate": round(1 - len(accepted) / len(test), 4),
        "accuracy_when_answered": round(sum(gold[i] == pred[i] for i in accepted) / max(len(accepted), 1), 4),
        "train_seconds": round(train_s, 1),
    }
    ckpt = RouterCheckpoint(layer=layer, hidden_size=llm.hidden_size, threshold=threshold, model_name=llm.name,
                            state_dict=mlp.state_dict(), metrics=metrics)
    if out is not None:
        ckpt.save(out)
        out.with_suffix(".metrics.json").write_text(json.dumps(metrics, indent=2) + "\n")
    return ckpt
