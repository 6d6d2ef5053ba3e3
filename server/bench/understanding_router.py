"""The router table: per-class precision and recall and overall accuracy on the Question Set's test split.

All methods classify the same stratified sample of the test split (never the 1,200-row router split
they train on): the shipped hidden-state router, the zero-shot prompted baseline (two intents only, so
it is scored on qa/robot), the ``semantic-router`` library and the direct fine-tune (LoRA). An
abstention (``unsure``, or no route from semantic-router) counts as an error in the accuracy; the
argmax accuracy without abstention is reported beside it.
"""

from __future__ import annotations

import random
import time
from collections.abc import Callable, Sequence
from typing import Any

from server.router.hidden_state import CLASSES

#: The two intents the prompted baseline knows, and how the three classes fold onto them.
INTENT_OF = {"general": "qa", "medical": "qa", "robot": "robot"}
ABSTAIN = "unsure"
PAPER = {"hidden-state-mlp": 0.98, "direct-finetune-lora": 0.91}


def precision_recall(gold: Sequence[str], pred: Sequence[str | None], classes: Sequence[str]) -> dict[str, Any]:
    """Per-class precision/recall and accuracy; a ``None``/``unsure`` prediction is wrong for every class
    (it lowers recall and accuracy, never precision)."""
    if len(gold) != len(pred):
        raise ValueError("gold and pred differ in length")
    per_class = {}
    for c in classes:
        tp = sum(g == p == c for g, p in zip(gold, pred, strict=True))
        npred, ngold = sum(p == c for p in pred), sum(g == c for g in gold)
        per_class[c] = {"precision": round(tp / npred, 4) if npred else 0.0,
                        "recall": round(tp / ngold, 4) if ngold else 0.0, "n": ngold}
    n = len(gold)
    return {"accuracy": round(sum(g == p for g, p in zip(gold, pred, strict=True)) / n, 4) if n else 0.0,
            "abstained": sum(p in (None, ABSTAIN) for p in pred), "per_class": per_class}


def eval_sample(rows: Sequence[dict[str, Any]], per_class: int, seed: int = 0) -> list[dict[str, Any]]:
    """``per_class`` test-split rows of each class, drawn with ``seed``."""
    rng = random.Random(seed)
    out: list[dict[str, Any]] = []
    for c in CLASSES:
        pool = [r for r in rows if r["split"] == "test" and r["class"] == c]
        out += rng.sample(pool, min(per_class, len(pool)))
    return out


def score_method(name: str, gold: Sequence[str], classify: Callable[[list[str]], Sequence[str | None]],
                 texts: list[str], *, argmax: Callable[[list[str]], Sequence[str]] | None = None,
                 three_class: bool = True, extra: dict | None = None) -> dict[str, Any]:
    """One row of the table; ``classify`` returns classes (or intents when ``three_class`` is False)."""
    t0 = time.perf_counter()
    pred = list(classify(texts))
    seconds = time.perf_counter() - t0
    gold_intent = [INTENT_OF[g] for g in gold]
    if three_class:
        row = precision_recall(gold, pred, CLASSES)
        row["intent"] = precision_recall(gold_intent, [INTENT_OF.get(p or "", p) for p in pred], ("qa", "robot"))
        if argmax is not None:
            row["accuracy_argmax"] = precision_recall(gold, list(argmax(texts)), CLASSES)["accuracy"]
    else:
        row = {"accuracy": None, "per_class": None, "intent": precision_recall(gold_intent, pred, ("qa", "robot"))}
    row.update({"method": name, "n": len(gold), "ms_per_request": round(seconds * 1e3 / max(len(gold), 1), 1),
                "paper_accuracy": PAPER.get(name), **(extra or {})})
    return row
