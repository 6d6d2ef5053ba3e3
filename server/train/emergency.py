"""``uspilot train emergency``: the emergency detector (server/emergency/detector.py).

Data (all hand-written for the project, data/emergency/, each file by a different writer):

- ``train.jsonl`` (320: 160 emergencies, 160 near misses: questions about symptoms, past or negated
  ones, mild discomfort, scan requests, idioms, a relative's old stroke) and ``train_extra.jsonl``
  (600: 220 emergencies, 380 harder near misses, routine staff talk) — trained on;
- ordinary texts the service hears every day — the train split of the Instruction Set's requests and
  of the project's questions (``server.train.live.hash_split``) — trained on as ``none``, so the head
  does not learn that every medical word is an emergency;
- ``dev.jsonl`` (120) and the val split of the ordinary texts — the threshold only;
- ``test.jsonl`` (240, by a writer who never saw the head) — never read here: the bench
  (``uspilot bench answers``) reports it.

The n-gram vocabularies are fitted on the train texts only.

Threshold rule (on dev): the one that minimises ``MISS_COST`` × missed emergencies + false alarms. A
missed emergency leaves a person without help while a probe may still press on them; a false alarm
stops a scan and says "tell the staff". The cost ratio is stated, not tuned.
"""

from __future__ import annotations

import json
import time
from collections.abc import Sequence
from pathlib import Path

from server.classify.ngram_lr import NgramLRCheckpoint, fit_ngram_lr
from server.emergency.detector import CLASSES, EmergencyDetector
from server.llm.sentence_encoder import get_sentence_encoder
from server.train.live import REPO_DATA, _read_jsonl, hash_split

EMERGENCY_DIR = REPO_DATA / "emergency"
#: The training files: the first writer's set, and a third writer's harder near misses.
TRAIN_FILES = ("train.jsonl", "train_extra.jsonl")
#: One missed emergency weighs as much as this many false alarms when the threshold is chosen.
MISS_COST = 10.0
#: Thresholds tried on dev.
THRESHOLD_GRID = tuple(round(0.02 * k, 2) for k in range(1, 50))
#: The logistic regression's inverse regularisation. On dev, with both training files and negation
#: marks: C=1 caught all 60 emergencies with 4 of 60 near misses fired, C=4 with 5, C=16 (without the
#: marks) with 9.
REGULARISATION = 1.0


def labelled_rows(name: str) -> list[dict]:
    """``{text, label (0/1), kind}`` from one of the hand-written emergency files."""
    rows = _read_jsonl(EMERGENCY_DIR / name)
    return [{"text": r["text"], "label": int(r["label"] == "emergency"), "kind": r["kind"]} for r in rows]


def ordinary_rows(split: str, data: Path = REPO_DATA) -> list[dict]:
    """Requests and questions of one split, all ``none`` (label 0, kind ``ordinary``)."""
    texts = [r["instruction"] for r in _read_jsonl(data / "instructions" / "instruction_set.jsonl")
             if r["split"] == split]
    for name in ("ultrasound_qa.jsonl", "hard_negatives.jsonl"):
        texts += [q["question"] for q in _read_jsonl(data / "questions" / name) if hash_split(q["question"]) == split]
    return [{"text": t, "label": 0, "kind": "ordinary"} for t in dict.fromkeys(texts)]


def choose_threshold(scores: Sequence[float], labels: Sequence[int], miss_cost: float = MISS_COST) -> float:
    """The grid threshold with the lowest ``miss_cost`` × misses + false alarms (ties: the higher one)."""
    def cost(t: float) -> float:
        missed = sum(s < t and y == 1 for s, y in zip(scores, labels, strict=True))
        false = sum(s >= t and y == 0 for s, y in zip(scores, labels, strict=True))
        return miss_cost * missed + false
    return min(reversed(THRESHOLD_GRID), key=cost)


def detection_report(scores: Sequence[float], rows: Sequence[dict], threshold: float) -> dict:
    """Recall on emergencies, false-alarm rate on near misses and on ordinary texts, misses by kind."""
    fired = [s >= threshold for s in scores]
    def rate(pick) -> dict:
        idx = [i for i, r in enumerate(rows) if pick(r)]
        return {"n": len(idx), "fired": round(sum(fired[i] for i in idx) / len(idx), 4) if idx else 0.0}
    out = {"threshold": threshold,
           "emergency": rate(lambda r: r["label"] == 1),
           "near_miss": rate(lambda r: r["label"] == 0 and r["kind"] != "ordinary"),
           "ordinary": rate(lambda r: r["kind"] == "ordinary")}
    out["missed"] = [r["text"] for r, f in zip(rows, fired, strict=True) if r["label"] == 1 and not f]
    out["false_alarms"] = [r["text"] for r, f in zip(rows, fired, strict=True) if r["label"] == 0 and f]
    return out


def train_emergency(*, c: float = REGULARISATION, train_files: Sequence[str] = TRAIN_FILES,
                    out: Path | None = None) -> NgramLRCheckpoint:
    """Fit on the training files + ordinary train texts, choose the threshold on dev; save when ``out`` is given."""
    train = [r for name in train_files for r in labelled_rows(name)] + ordinary_rows("train")
    dev = labelled_rows("dev.jsonl") + ordinary_rows("val")
    t0 = time.perf_counter()
    encoder = get_sentence_encoder()
    ckpt = fit_ngram_lr([r["text"] for r in train], [CLASSES[r["label"]] for r in train], CLASSES, c=c,
                        encoder=encoder)
    ckpt.thresholds = {"emergency": 0.5}
    dev_scores = EmergencyDetector(ckpt, encoder).scores([r["text"] for r in dev])
    threshold = choose_threshold(dev_scores, [r["label"] for r in dev])
    ckpt.thresholds = {"emergency": threshold}
    ckpt.metrics = {"regularisation_c": c, "train_files": list(train_files), "miss_cost": MISS_COST,
                    "n": {"train": len(train), "dev": len(dev)},
                    "threshold_rule": f"min over {THRESHOLD_GRID[0]}..{THRESHOLD_GRID[-1]} of {MISS_COST} x missed + "
                                      "false alarms on dev (data/emergency/dev.jsonl + ordinary val texts)",
                    "dev": detection_report(dev_scores, dev, threshold),
                    "seconds": round(time.perf_counter() - t0, 1)}
    if out is not None:
        ckpt.save(out)
        out.with_suffix(".metrics.json").write_text(json.dumps(ckpt.metrics, indent=2) + "\n")
    return ckpt
