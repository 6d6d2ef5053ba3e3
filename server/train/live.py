"""``uspilot train live``: the live-command head on the router's own features.

Data (all shipped in the project):

- data/instructions/instruction_set.jsonl: a row whose plan is one live-control API is that class;
  every other row (examination requests, symptom descriptions) is ``none``. Its own train/val/test
  split is kept.
- data/questions/ultrasound_qa.jsonl and hard_negatives.jsonl ("Does a kidney stone hurt?"): class
  ``none``, split 70/10/20 into train/val/test by a SHA-1 hash of the text (deterministic, and the same
  question always lands in the same split).
- data/instructions/live_train_extra.jsonl: hand-written live commands for training only (pauses with a
  reason, resuming after a false alarm, terse force steps: the kinds the head missed on val and test).
  One whose all-MiniLM-L6-v2 cosine to any val or test row reaches ``EXTRA_MAX_COSINE`` is left out,
  so none is a paraphrase of what the head is judged on. Opt-in (``uspilot train live --extra``): with
  them (seed 0) test live exact rose from 69 to 77 of 86, but one stop request fired a motion API
  ("Doctor, a bit lighter." → increase_force at ≥ 0.996), so the shipped head is trained without them.
- data/probes/live_commands.jsonl: evaluation only. Its labels call "stop" ``interrupt`` where the
  Instruction Set may say ``emergency_stop``, so besides the exact API it is scored by direction:
  stop-direction (interrupt, emergency_stop, decrease_force) versus motion-direction (continue,
  increase_force) versus none.

Features are computed once (the LLM and the sentence encoder are frozen; texts sorted by length, batches
of 32; with ``sentence``, the default, each text's all-MiniLM-L6-v2 vector joins its pooled LLM features,
see ``server.planner.live_head``), then the MLP
trains (200 epochs, AdamW, lr 1e-3) on a class-weighted cross entropy: each class weighs
n_max / n_class (fully balanced), so the ~350 live rows are not drowned by ~2,450 ``none`` rows; on val
in a trial on layer-20 features this beat square-root weights and 60 epochs (val live exact accuracy at
argmax 0.93 against 0.78).

Threshold (calibrated on val): over val's live predictions (top class not ``none``), sorted by
confidence, the threshold is the lowest confidence t such that the predictions with confidence ≥ t
are right with precision ≥ ``threshold_precision`` (0.98), floored at 0.5. "Right" is the gold API,
or any stop-direction API for a stop-direction request (interrupt for "Stop stop, I need to tell
you something", labelled emergency_stop, stops the robot all the same; the Instruction Set and the
probes disagree on exactly this); a motion API must be exact, and any live API on a ``none`` row is
wrong (a live API must
at least hold the majority). If no t reaches the target the threshold is 1.0 (the head never fires
and the request goes the normal way). Metrics on test go into the checkpoint and a JSON beside it.
"""

from __future__ import annotations

import hashlib
import json
import random
import re
import time
from collections import Counter
from collections.abc import Sequence
from pathlib import Path

import torch
from rich.progress import track

from server.llm.base import LLMBackend, feature_precision
from server.llm.sentence_encoder import get_sentence_encoder
from server.planner.live_head import (
    LIVE_CLASSES,
    NONE,
    SENTENCE_SCALE,
    STOP_DIRECTION,
    LiveHeadCheckpoint,
    head_features,
)
from server.router.hidden_state import FEATURE_BATCH, MAX_CHARS, RouterMLP, router_features

REPO_DATA = Path(__file__).resolve().parents[2] / "data"
THRESHOLD_FLOOR = 0.5
#: The extra training phrases' file, and the cosine to a val/test row at which one is left out.
EXTRA_FILE = Path("instructions") / "live_train_extra.jsonl"
EXTRA_MAX_COSINE = 0.85
#: Phrases every training run reports (predicted class and confidence): the measured failures and controls.
PHRASES = ("that hurts", "ouch, that hurts", "pause for a moment", "stop", "carry on", "press harder",
           "too much pressure", "Does a kidney stone hurt?", "Scan my liver please")


def _read_jsonl(path: Path) -> list[dict]:
    if not path.is_file():
        raise FileNotFoundError(f"{path} not found")
    return [json.loads(line) for line in path.read_text(encoding="utf-8").split("\n") if line.strip()]


def hash_split(text: str) -> str:
    """70/10/20 train/val/test by the SHA-1 of the text."""
    bucket = int(hashlib.sha1(text.encode("utf-8")).hexdigest(), 16) % 10
    return "train" if bucket < 7 else "val" if bucket == 7 else "test"


def instruction_label(apis: Sequence[dict]) -> str:
    names = [a["api"] for a in apis]
    return names[0] if len(names) == 1 and names[0] in LIVE_CLASSES[1:] else NONE


def load_extra_rows(data: Path, held_out: Sequence[str]) -> tuple[list[dict], list[str]]:
    """The extra training phrases as train rows (source ``extra``), and those left out for lying within
    ``EXTRA_MAX_COSINE`` of a ``held_out`` text. A missing file gives none."""
    path = data / EXTRA_FILE
    if not path.is_file():
        return [], []
    extra = _read_jsonl(path)
    bad = [e for e in extra if e.get("api") not in LIVE_CLASSES[1:] or not str(e.get("text", "")).strip()]
    if bad:
        raise ValueError(f"{path}: each line needs a text and an api among {', '.join(LIVE_CLASSES[1:])}: {bad[0]}")
    encoder = get_sentence_encoder()
    near = (encoder.encode([e["text"] for e in extra]) @ encoder.encode(list(held_out)).T).max(dim=1).values
    kept = [{"text": e["text"], "label": e["api"], "split": "train", "source": "extra"}
            for e, c in zip(extra, near.tolist(), strict=True) if c < EXTRA_MAX_COSINE]
    dropped = [e["text"] for e, c in zip(extra, near.tolist(), strict=True) if c >= EXTRA_MAX_COSINE]
    return kept, dropped


def load_live_rows(data: Path = REPO_DATA, extra: bool = False) -> list[dict]:
    """``{text, label, split, source}`` rows; source is ``instruction``, ``question`` or ``extra``
    (train only; see :func:`load_extra_rows`)."""
    rows = [{"text": r["instruction"], "label": instruction_label(r["api"]), "split": r["split"],
             "source": "instruction"} for r in _read_jsonl(data / "instructions" / "instruction_set.jsonl")]
    seen = {r["text"] for r in rows}
    for name in ("ultrasound_qa.jsonl", "hard_negatives.jsonl"):
        for q in _read_jsonl(data / "questions" / name):
            text = q["question"]
            if text in seen:
                continue
            seen.add(text)
            rows.append({"text": text, "label": NONE, "split": hash_split(text), "source": "question"})
    if extra:
        held_out = [r["text"] for r in rows if r["split"] != "train"]
        rows += [r for r in load_extra_rows(data, held_out)[0] if r["text"] not in seen]
    return rows


def load_probes(data: Path = REPO_DATA) -> list[dict]:
    """``{text, label}`` from data/probes/live_commands.jsonl (``api: null`` is ``none``)."""
    return [{"text": p["text"], "label": p["api"] or NONE}
            for p in _read_jsonl(data / "probes" / "live_commands.jsonl")]


def direction(label: str) -> str:
    return NONE if label == NONE else "stop" if label in STOP_DIRECTION else "motion"


def _normal(text: str) -> str:
    return re.sub(r"[^a-z0-9 ]+", "", text.lower()).strip()


def sorted_features(llm: LLMBackend, texts: Sequence[str], layer: int, label: str = "features") -> torch.Tensor:
    """Features in input order, computed over length-sorted batches of 32 (little padding)."""
    texts = [t[:MAX_CHARS] for t in texts]
    order = sorted(range(len(texts)), key=lambda i: len(texts[i]))
    batches = [[texts[i] for i in order[k:k + FEATURE_BATCH]] for k in range(0, len(order), FEATURE_BATCH)]
    chunks = [router_features(llm, b, layer) for b in track(batches, description=label)]
    feats = torch.cat(chunks)
    out = torch.empty_like(feats)
    out[torch.tensor(order)] = feats
    return out


def class_weights(labels: Sequence[int], n_classes: int, power: float = 0.5) -> torch.Tensor:
    """(n_max / n_class) ** power per class: 0 is plain cross entropy, 1 fully balanced."""
    counts = torch.bincount(torch.tensor(labels), minlength=n_classes).clamp(min=1).float()
    return (counts.max() / counts) ** power


def _right(pred: int, gold: int) -> bool:
    """A live prediction is right when exact, or when request and answer both stop the robot."""
    return pred == gold or (LIVE_CLASSES[pred] in STOP_DIRECTION and LIVE_CLASSES[gold] in STOP_DIRECTION)


def calibrate_threshold(probs: torch.Tensor, gold: Sequence[int], target: float,
                        floor: float = THRESHOLD_FLOOR) -> float:
    """The lowest confidence whose accepted live predictions keep (stop-safe) precision ≥ ``target``."""
    conf, pred = probs.max(dim=-1)
    live = sorted(((float(c), _right(int(p), g)) for c, p, g in zip(conf, pred, gold, strict=True) if int(p) != 0),
                  key=lambda x: -x[0])
    best, correct = None, 0
    for i, (c, ok) in enumerate(live):
        correct += ok
        tied_next = i + 1 < len(live) and live[i + 1][0] == c
        if not tied_next and correct / (i + 1) >= target:
            best = c
    return 1.0 if best is None else max(best, floor)


def served(probs: torch.Tensor, threshold: float) -> list[int]:
    """What ``LiveCommandHead.detect`` answers, as class indices: a live class below threshold is none."""
    conf, pred = probs.max(dim=-1)
    return [int(p) if int(p) != 0 and float(c) >= threshold else 0 for c, p in zip(conf, pred, strict=True)]


def _per_class(gold: Sequence[int], pred: Sequence[int]) -> dict:
    out = {}
    for k, name in enumerate(LIVE_CLASSES):
        tp = sum(g == p == k for g, p in zip(gold, pred, strict=True))
        npred, ngold = list(pred).count(k), list(gold).count(k)
        out[name] = {"precision": round(tp / npred, 4) if npred else 0.0,
                     "recall": round(tp / ngold, 4) if ngold else 0.0, "n": ngold}
    return out


def _rate(flags: Sequence[bool]) -> float:
    return round(sum(flags) / len(flags), 4) if flags else 0.0


def evaluate(probs: torch.Tensor, gold: Sequence[int], threshold: float, sources: Sequence[str] | None = None) -> dict:
    """Served-prediction metrics: accuracy, per class, live recall/precision, direction, false live rates."""
    pred = served(probs, threshold)
    names = [LIVE_CLASSES[g] for g in gold]
    out = {
        "n": len(gold), "accuracy": _rate([g == p for g, p in zip(gold, pred, strict=True)]),
        "argmax_accuracy": _rate([g == int(p.argmax()) for g, p in zip(gold, probs, strict=True)]),
        "direction_accuracy": _rate([direction(LIVE_CLASSES[g]) == direction(LIVE_CLASSES[p])
                                     for g, p in zip(gold, pred, strict=True)]),
        "per_class": _per_class(gold, pred),
    }
    live = [i for i, g in enumerate(gold) if g != 0]
    fired = [i for i, p in enumerate(pred) if p != 0]
    out["live_recall"] = _rate([pred[i] != 0 for i in live])
    out["live_exact_accuracy"] = _rate([pred[i] == gold[i] for i in live])
    out["live_precision"] = _rate([pred[i] == gold[i] for i in fired])
    out["stop_requests_to_motion"] = sum(direction(names[i]) == "stop" and direction(LIVE_CLASSES[pred[i]]) == "motion"
                                         for i in live)
    if sources is not None:
        for source in ("question", "instruction"):
            negatives = [i for i, g in enumerate(gold) if g == 0 and sources[i] == source]
            key = "false_live_rate_questions" if source == "question" else "false_live_rate_examination"
            out[key] = _rate([pred[i] != 0 for i in negatives])
            out[key.replace("rate", "n")] = len(negatives)
    return out


def _phrase_report(probs: torch.Tensor, texts: Sequence[str], threshold: float) -> dict:
    report = {}
    for text, p in zip(texts, probs, strict=True):
        k = int(p.argmax())
        label, conf = LIVE_CLASSES[k], float(p[k])
        report[text] = {"class": label, "confidence": round(conf, 4),
                        "api": label if k != 0 and conf >= threshold else None}
    return report


def fit_mlp(x: torch.Tensor, y: torch.Tensor, *, hidden: int, epochs: int, lr: float = 1e-3, seed: int = 0,
            weight_power: float = 1.0, show: bool = True, n_classes: int = len(LIVE_CLASSES)) -> RouterMLP:
    """A head's MLP on fixed features, class-weighted cross entropy, AdamW, batches of 64 (the live head's
    six classes by default; the emergency head has two)."""
    torch.manual_seed(seed)
    mlp = RouterMLP(hidden, n_classes=n_classes)
    weights = class_weights(y.tolist(), n_classes, weight_power)
    opt = torch.optim.AdamW(mlp.parameters(), lr=lr, weight_decay=0.01)
    epochs_iter = track(range(epochs), description="training") if show else range(epochs)
    for _ in epochs_iter:
        mlp.train()
        for idx in torch.randperm(len(y)).split(64):
            opt.zero_grad()
            loss = torch.nn.functional.cross_entropy(mlp(x[idx]), y[idx], weight=weights)
            loss.backward()
            opt.step()
    mlp.eval()
    return mlp


def train_live(llm: LLMBackend, rows: list[dict], *, layer: int, probes: list[dict] | None = None, seed: int = 0,
               epochs: int = 200, lr: float = 1e-3, threshold_precision: float = 0.98,
               phrases: Sequence[str] = PHRASES, out: Path | None = None, sentence: bool = True) -> LiveHeadCheckpoint:
    """Train, calibrate on val, evaluate on test (and the probes); save when ``out`` is given.

    ``sentence``: the all-MiniLM-L6-v2 vector joins the LLM features (``live_head.head_features``)."""
    probes = probes or []
    rng = random.Random(seed)
    by_split = {s: [r for r in rows if r["split"] == s] for s in ("train", "val", "test")}
    rng.shuffle(by_split["train"])
    if not by_split["train"] or not by_split["val"]:
        raise ValueError("train_live needs train and val rows")
    t0 = time.perf_counter()
    texts = [r["text"] for s in ("train", "val", "test") for r in by_split[s]]
    texts += [p["text"] for p in probes] + list(phrases)
    encoder = get_sentence_encoder() if sentence else None
    feats = head_features(sorted_features(llm, texts, layer), texts, encoder)
    feature_s = time.perf_counter() - t0
    cuts, k = {}, 0
    for s in ("train", "val", "test"):
        cuts[s] = feats[k:k + len(by_split[s])]
        k += len(by_split[s])
    x_probe, x_phrase = feats[k:k + len(probes)], feats[k + len(probes):]
    gold = {s: [LIVE_CLASSES.index(r["label"]) for r in by_split[s]] for s in by_split}

    t1 = time.perf_counter()
    mlp = fit_mlp(cuts["train"], torch.tensor(gold["train"]), hidden=feats.shape[1], epochs=epochs, lr=lr,
                  seed=seed)
    train_s = time.perf_counter() - t1
    with torch.inference_mode():
        probs = {s: torch.softmax(mlp(cuts[s]), dim=-1) for s in cuts}
        p_probe = torch.softmax(mlp(x_probe), dim=-1) if probes else None
        p_phrase = torch.softmax(mlp(x_phrase), dim=-1) if phrases else None
    threshold = calibrate_threshold(probs["val"], gold["val"], threshold_precision)

    train_texts = {_normal(r["text"]) for r in by_split["train"]}
    metrics = {
        "layer": layer, "features": feature_precision(llm), "sentence_dim": encoder.dim if encoder else 0,
        "sentence_scale": SENTENCE_SCALE,
        "seed": seed, "epochs": epochs, "threshold": round(threshold, 4),
        "threshold_rule": f"lowest val confidence keeping live precision >= {threshold_precision} (exact, or "
                          f"stop-direction for a stop-direction request), floor {THRESHOLD_FLOOR}",
        "n": {s: len(by_split[s]) for s in by_split},
        "classes": {s: dict(Counter(r["label"] for r in by_split[s])) for s in by_split},
        "extra_train_rows": sum(r["source"] == "extra" for r in by_split["train"]),
        "val": evaluate(probs["val"], gold["val"], threshold, [r["source"] for r in by_split["val"]]),
        "feature_seconds": round(feature_s, 1), "train_seconds": round(train_s, 1),
    }
    if by_split["test"]:
        metrics["test"] = evaluate(probs["test"], gold["test"], threshold, [r["source"] for r in by_split["test"]])
    if probes:
        gold_probe = [LIVE_CLASSES.index(p["label"]) for p in probes]
        metrics["probes"] = evaluate(p_probe, gold_probe, threshold)
        metrics["probes"]["seen_in_train"] = sum(_normal(p["text"]) in train_texts for p in probes)
        metrics["probes"]["errors"] = {p["text"]: LIVE_CLASSES[s] for p, s, g in
                                       zip(probes, served(p_probe, threshold), gold_probe, strict=True) if s != g}
    if phrases:
        metrics["phrases"] = _phrase_report(p_phrase, list(phrases), threshold)
    ckpt = LiveHeadCheckpoint(layer=layer, hidden_size=llm.hidden_size, threshold=threshold, model_name=llm.name,
                              classes=LIVE_CLASSES, state_dict=mlp.state_dict(), metrics=metrics,
                              sentence_dim=encoder.dim if encoder else 0, sentence_scale=SENTENCE_SCALE)
    if out is not None:
        ckpt.save(out)
        out.with_suffix(".metrics.json").write_text(json.dumps(metrics, indent=2) + "\n")
    return ckpt
