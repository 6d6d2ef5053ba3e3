"""``uspilot bench adapters``: do the knowledge adapters beat the base model where they are used?

* QA: ROUGE-L F1 (longest common subsequence of lower-cased word tokens, as the ``rouge-score``
  package tokenises) of the answer against the reference, on the fixed-seed held-out 10 % of
  data/questions/ultrasound_qa.jsonl (:func:`server.train.adapter.qa_split`), base vs ``qa`` adapter,
  same prompt and token budget as /answer.
* Decomposition: the LLMEG planner end to end (decompose → select → order → arguments) on the
  Instruction Set's test split, base (few-shot prompt) vs ``robot`` adapter (zero-shot prompt); a success
  is the exact API chain, and separately the exact chain with arguments.

These figures decide the defaults (settings ``answer.adapter``, ``planner.decompose_adapter``).
"""

from __future__ import annotations

import json
import re
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from tqdm import tqdm

from server.llm.base import LLMBackend

_TOKEN = re.compile(r"[a-z0-9]+")


def _tokens(text: str) -> list[str]:
    return _TOKEN.findall(text.lower())


def rouge_l(prediction: str, reference: str) -> float:
    """ROUGE-L F1 of ``prediction`` against ``reference`` (0 when either has no word)."""
    a, b = _tokens(prediction), _tokens(reference)
    if not a or not b:
        return 0.0
    prev = [0] * (len(b) + 1)
    for x in a:
        cur = [0]
        for j, y in enumerate(b, 1):
            cur.append(prev[j - 1] + 1 if x == y else max(prev[j], cur[j - 1]))
        prev = cur
    lcs = prev[-1]
    if lcs == 0:
        return 0.0
    precision, recall = lcs / len(a), lcs / len(b)
    return 2 * precision * recall / (precision + recall)


def qa_bench(llm: LLMBackend, rows: Sequence[dict], adapters: Sequence[str], *, max_new_tokens: int,
             batch_size: int = 8, samples: int = 10, progress: bool = True) -> dict[str, Any]:
    from server.qa.base_answer import BaseModelQA

    qa = BaseModelQA(llm, max_new_tokens=max_new_tokens)
    out: dict[str, Any] = {"n_test": len(rows), "metric": "ROUGE-L F1 vs reference", "adapters": {}}
    answers: dict[str, list[str]] = {}
    for name in adapters:
        t0 = time.perf_counter()
        texts: list[str] = []
        for k in tqdm(range(0, len(rows), batch_size), desc=f"qa {name}", disable=not progress):
            batch = [r["question"] for r in rows[k:k + batch_size]]
            texts.extend(a.text for a in qa.answer_many(batch, adapter=name))
        scores = [rouge_l(t, r["answer"]) for t, r in zip(texts, rows, strict=True)]
        answers[name] = texts
        out["adapters"][name] = {"rouge_l": round(sum(scores) / len(scores), 4),
                                 "mean_words": round(sum(len(t.split()) for t in texts) / len(texts), 1),
                                 "seconds": round(time.perf_counter() - t0, 1)}
    out["samples"] = [{"question": r["question"], "reference": r["answer"], **{n: answers[n][i] for n in adapters}}
                      for i, r in enumerate(rows[:samples])]
    return out


def plan_bench(services: Any, rows: Sequence[dict], adapters: Sequence[str], progress: bool = True) -> dict[str, Any]:
    """Exact API chain (and chain with arguments) of the whole /plan pipeline (live head, router, LLMEG),
    per decomposition adapter (the planner's default swapped for the run, as the setting would)."""
    out: dict[str, Any] = {"n_test": len(rows), "pipeline": "services.plan (live head → router → LLMEG)",
                           "adapters": {}}
    planner = services.planner
    default = planner.decompose_adapter
    for name in adapters:
        t0 = time.perf_counter()
        chain = args = 0
        by_kind: dict[str, list[int]] = {}
        planner.decompose_adapter = name
        try:
            plans = [services.plan(r["instruction"]).plan
                     for r in tqdm(rows, desc=f"plan {name}", disable=not progress)]
        finally:
            planner.decompose_adapter = default
        for r, plan in zip(rows, plans, strict=True):
            got = [(s.api, s.args) for s in plan.steps]
            want = [(c["api"], c["args"]) for c in r["api"]]
            ok = [a for a, _ in got] == [a for a, _ in want]
            chain += ok
            args += got == want
            by_kind.setdefault(r["kind"], []).append(int(ok))
        n = max(len(rows), 1)
        out["adapters"][name] = {"exact_chain": round(chain / n, 4), "exact_with_args": round(args / n, 4),
                                 "by_kind": {k: round(sum(v) / len(v), 4) for k, v in sorted(by_kind.items())},
                                 "s_per_plan": round((time.perf_counter() - t0) / n, 2)}
    return out


def stratified_rows(rows: Sequence[dict], limit: int | None, key: str = "kind") -> list[dict]:
    """The first ``limit`` rows taken round-robin over ``key``, so a short run still covers every kind."""
    if not limit or limit >= len(rows):
        return list(rows)
    groups: dict[str, list[dict]] = {}
    for r in rows:
        groups.setdefault(str(r.get(key)), []).append(r)
    queues = [list(v) for _, v in sorted(groups.items())]
    out: list[dict] = []
    while len(out) < limit:
        for q in queues:
            if q and len(out) < limit:
                out.append(q.pop(0))
    return out


def run_adapter_bench(services: Any, *, qa_limit: int | None, plan_limit: int | None, progress: bool = True,
                      qa_data: Path | None = None, plan_data: Path | None = None,
                      parts: Sequence[str] = ("qa", "plan")) -> dict[str, Any]:
    from server.train.adapter import QA_DATA, ROBOT_DATA, _jsonl, qa_split

    llm = services.llm
    report: dict[str, Any] = {"model": llm.name, "adapters_loaded": list(llm.adapters)}
    if "qa" in parts:
        _, test = qa_split(_jsonl(qa_data or QA_DATA))
        names = ["base", *(["qa"] if "qa" in llm.adapters else [])]
        report["qa"] = qa_bench(llm, test[:qa_limit] if qa_limit else test, names,
                                max_new_tokens=services.settings.answer.answer_tokens, progress=progress)
    if "plan" in parts:
        rows = [r for r in _jsonl(plan_data or ROBOT_DATA) if r.get("split") == "test"]
        names = ["base", *(["robot"] if "robot" in llm.adapters else [])]
        report["plan"] = plan_bench(services, stratified_rows(rows, plan_limit), names, progress=progress)
    return report


def write_report(report: dict[str, Any], path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(report, indent=2) + "\n", encoding="utf-8")
