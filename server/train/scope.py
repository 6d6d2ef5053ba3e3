"""``uspilot train scope``: the learned referral check (server/qa/scope_model.py).

Data: ``data/questions/scope_train.jsonl`` and ``data/questions/scope_train_v2.jsonl`` (hand-written
medication, diagnosis, prescription and answerable questions, by two writers who never saw the QA sets;
the second wrote general questions that look like readings of one's own result — "what does hypoechoic
mean" beside "my report says hypoechoic, is it cancer" — so the check learns the difference) and the project's ultrasound questions
(``ultrasound_qa.jsonl``, ``hard_negatives.jsonl``) as ``answerable``. The threshold is chosen on the QA
dev set (data/eval/qa_dev.jsonl): its medication, diagnosis and prescription questions must be referred,
its answerable and paraphrased questions must not (its not-covered and general questions are left to the
retrieval threshold); training questions within MiniLM cosine 0.85 of any QA dev or test question
(both clean test sets) are left out first. Rule: the grid threshold minimising ``MISS_COST`` × missed referrals + needless
referrals (ties: the lowest), the model's own and the patterns' together, as served. A missed dose question is worse than a
needless "ask your pharmacist"; the ratio is stated, not tuned. The clean test set is never read here.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

from server.classify.ngram_lr import NgramLRCheckpoint, fit_ngram_lr
from server.llm.sentence_encoder import get_sentence_encoder
from server.qa.scope import out_of_scope
from server.qa.scope_model import CLASSES, REFER, ScopeModel
from server.train.live import REPO_DATA, _read_jsonl

#: The hand-written training questions, one file per writer.
SCOPE_TRAIN = (REPO_DATA / "questions" / "scope_train.jsonl", REPO_DATA / "questions" / "scope_train_v2.jsonl")
QA_DEV = REPO_DATA / "eval" / "qa_dev.jsonl"
#: The clean test sets: never read here except to keep training questions away from them.
QA_TESTS = (REPO_DATA / "eval" / "qa_test.jsonl", REPO_DATA / "eval" / "qa_scope_test_v2.jsonl")
MISS_COST = 2.0
#: Chosen on dev with the class weights: balanced weights (C=1) referred 29 of 70 answerable dev questions at
#: a threshold of 0.5, the casual ones (the answerable class is mostly the project's formal questions);
#: plain weights referred 8 (C=1) or 9 (C=4), and at C=4 the model alone caught 21 of 23 at 0.7.
REGULARISATION = 4.0
BALANCED = False
THRESHOLD_GRID = tuple(round(0.05 * k, 2) for k in range(2, 20))
REFERRED_KINDS = frozenset(CLASSES[1:])


#: A training question this close (MiniLM cosine) to a QA dev or test question is left out, so no
#: evaluation question is learned by heart, whoever wrote it.
MAX_COSINE_TO_EVAL = 0.85


def decontaminated(rows: list[tuple[str, str]]) -> tuple[list[tuple[str, str]], int]:
    """``rows`` without those within ``MAX_COSINE_TO_EVAL`` of a QA dev or test question, and how many went."""
    encoder = get_sentence_encoder()
    held_out = [r["question"] for path in (QA_DEV, *QA_TESTS) for r in _read_jsonl(path)]
    near = (encoder.encode([q for q, _ in rows]) @ encoder.encode(held_out).T).max(dim=1).values.tolist()
    kept = [row for row, c in zip(rows, near, strict=True) if c < MAX_COSINE_TO_EVAL]
    return kept, len(rows) - len(kept)


def training_rows() -> list[tuple[str, str]]:
    rows = list(dict.fromkeys((r["question"], r["label"]) for path in SCOPE_TRAIN for r in _read_jsonl(path)))
    seen = {q for q, _ in rows}
    for name in ("ultrasound_qa.jsonl", "hard_negatives.jsonl"):
        for r in _read_jsonl(REPO_DATA / "questions" / name):
            if r["question"] not in seen:
                rows.append((r["question"], "answerable"))
                seen.add(r["question"])
    return rows


def dev_rows() -> list[tuple[str, bool]]:
    """(question, must be referred) for the dev questions this check decides."""
    out = []
    for r in _read_jsonl(QA_DEV):
        if r["part"] != "out_of_scope":
            out.append((r["question"], False))
        elif r["scope_kind"] in REFERRED_KINDS:
            out.append((r["question"], True))
    return out


def train_scope(*, c: float = REGULARISATION, out: Path | None = None) -> NgramLRCheckpoint:
    t0 = time.perf_counter()
    encoder = get_sentence_encoder()
    rows, dropped = decontaminated(training_rows())
    ckpt = fit_ngram_lr([q for q, _ in rows], [label for _, label in rows], CLASSES, c=c, encoder=encoder,
                        balanced=BALANCED)
    ckpt.thresholds = {REFER: 0.5}
    dev = dev_rows()
    scores = [s for s, _ in ScopeModel(ckpt, encoder).refer_scores([q for q, _ in dev])]
    by_pattern = [out_of_scope(q) is not None for q, _ in dev]

    def errors(t: float) -> tuple[int, int]:
        referred = [p or s >= t for p, s in zip(by_pattern, scores, strict=True)]
        missed = sum(not r and must for r, (_, must) in zip(referred, dev, strict=True))
        needless = sum(r and not must for r, (_, must) in zip(referred, dev, strict=True))
        return missed, needless

    # Ties go to the lowest threshold: at equal dev cost, refer more (a needless referral costs less).
    threshold = min(THRESHOLD_GRID, key=lambda t: MISS_COST * errors(t)[0] + errors(t)[1])
    missed, needless = errors(threshold)
    ckpt.thresholds = {REFER: threshold}
    ckpt.metrics = {"regularisation_c": c, "balanced": BALANCED, "miss_cost": MISS_COST, "n_train": len(rows), "left_out_near_eval": dropped,
                    "threshold": threshold, "dev": {"must_refer": sum(m for _, m in dev),
                                                   "must_answer": sum(not m for _, m in dev),
                                                   "missed": missed, "needless": needless,
                                                   "patterns_only": dict(zip(("missed", "needless"),
                                                                             errors(2.0), strict=True))},
                    "seconds": round(time.perf_counter() - t0, 1)}
    if out is not None:
        ckpt.save(out)
        out.with_suffix(".metrics.json").write_text(json.dumps(ckpt.metrics, indent=2) + "\n")
    return ckpt
