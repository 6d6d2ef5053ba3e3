"""``uspilot train emergency``: the emergency detector (server/emergency/detector.py).

Data (all hand-written for the project, data/emergency/, each file by a different writer):

- ``train.jsonl`` (320: 160 emergencies, 160 near misses: questions about symptoms, past or negated
  ones, mild discomfort, scan requests, idioms, a relative's old stroke), ``train_extra.jsonl``
  (600: 220 emergencies, 380 harder near misses, routine staff talk) and ``train_v3.jsonl`` (700 by a
  seventh writer: staff reports in clinical words, self-harm and overdose, negated, past and
  hypothetical near misses) — trained on, less every line within MiniLM cosine ``MAX_COSINE_TO_HELD_OUT``
  of a dev or test line (writers of one brief write alike: 12 lines of ``train_extra`` were word for
  word lines of the first test set, which is why that set is development now);
- ordinary texts the service hears every day — the train split of the Instruction Set's requests and
  of the project's questions (``server.train.live.hash_split``) — trained on as ``none``, so the head
  does not learn that every medical word is an emergency;
- ``dev.jsonl`` (120), ``test.jsonl`` (240: the first test set, whose misses were read and quoted
  when it was reported, so it is development now) and the val split of the ordinary texts — the
  threshold only;
- ``test_v2.jsonl`` (300, by a writer who never saw the head or any other set) — never read here but
  to keep training lines away from it: the bench (``uspilot bench answers``) reports it.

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
#: The training files: the first writer's set, a third writer's harder near misses, a seventh writer's
#: clinical-register, self-harm, negated and hypothetical lines.
TRAIN_FILES = ("train.jsonl", "train_extra.jsonl", "train_v3.jsonl")
#: The development files (the threshold) and the clean test file (never read but to decontaminate).
DEV_FILES = ("dev.jsonl", "test.jsonl")
TEST_FILE = "test_v2.jsonl"
#: A training line this close (MiniLM cosine) to a dev or test line is left out.
MAX_COSINE_TO_HELD_OUT = 0.85
#: One missed emergency weighs as much as this many false alarms when the threshold is chosen.
MISS_COST = 10.0
#: Thresholds tried on dev.
THRESHOLD_GRID = tuple(round(0.02 * k, 2) for k in range(1, 50))
#: The logistic regression's inverse regularisation. On the first dev set, with the first two training
#: files and negation marks: C=1 caught all 60 emergencies with 4 of 60 near misses fired, C=4 with 5,
#: C=16 (without the marks) with 9. With the seventh writer's lines and decontamination, on the
#: development files (dev + the former test, 180 emergencies, 180 near misses): C=1 caught 99.4 % with
#: 5.0 % of near misses fired, C=2 99.4 % with 3.9 % (and 0.5 % of ordinary requests) — C=2 is kept.
REGULARISATION = 2.0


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


def decontaminated(rows: list[dict], held_out: Sequence[str], encoder) -> tuple[list[dict], int]:
    """``rows`` less those within ``MAX_COSINE_TO_HELD_OUT`` of a held-out text, and how many went."""
    near = (encoder.encode([r["text"] for r in rows]) @ encoder.encode(list(held_out)).T).max(dim=1).values
    kept = [r for r, c in zip(rows, near.tolist(), strict=True) if c < MAX_COSINE_TO_HELD_OUT]
    return kept, len(rows) - len(kept)


def train_emergency(*, c: float = REGULARISATION, train_files: Sequence[str] = TRAIN_FILES,
                    out: Path | None = None) -> NgramLRCheckpoint:
    """Fit on the training files + ordinary train texts, choose the threshold on dev; save when ``out`` is given."""
    t0 = time.perf_counter()
    encoder = get_sentence_encoder()
    labelled_dev = [r for name in DEV_FILES for r in labelled_rows(name)]
    held_out = [r["text"] for r in labelled_dev] + [r["text"] for r in labelled_rows(TEST_FILE)]
    train, dropped = decontaminated([r for name in train_files for r in labelled_rows(name)], held_out, encoder)
    train += ordinary_rows("train")
    dev = labelled_dev + ordinary_rows("val")
    ckpt = fit_ngram_lr([r["text"] for r in train], [CLASSES[r["label"]] for r in train], CLASSES, c=c,
                        encoder=encoder)
    ckpt.thresholds = {"emergency": 0.5}
    dev_scores = EmergencyDetector(ckpt, encoder).scores([r["text"] for r in dev])
    threshold = choose_threshold(dev_scores, [r["label"] for r in dev])
    ckpt.thresholds = {"emergency": threshold}
    ckpt.metrics = {"regularisation_c": c, "train_files": list(train_files), "miss_cost": MISS_COST,
                    "n": {"train": len(train), "dev": len(dev), "left_out_near_held_out": dropped},
                    "threshold_rule": f"min over {THRESHOLD_GRID[0]}..{THRESHOLD_GRID[-1]} of {MISS_COST} x missed + "
                                      f"false alarms on dev ({', '.join(DEV_FILES)} + ordinary val texts)",
                    "dev": detection_report(dev_scores, dev, threshold),
                    "seconds": round(time.perf_counter() - t0, 1)}
    if out is not None:
        ckpt.save(out)
        out.with_suffix(".metrics.json").write_text(json.dumps(ckpt.metrics, indent=2) + "\n")
    return ckpt
