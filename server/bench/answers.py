"""``uspilot bench answers``: the QA methods side by side on the hand-written QA sets, and the emergency check.

QA sets (data/eval/): ``qa_test.jsonl`` is the clean test set (160 questions by a writer who never saw
the system, committed before the grounded path was tuned); ``qa_scope_test_v2.jsonl`` a second clean
one (150: 100 out of scope, 50 answerable, by another writer, committed before the referral check was
retrained); ``qa_dev.jsonl`` (110) is the development set the retrieval weights, the coverage threshold
and the referral patterns were chosen on. Each has up to three parts: ``answerable`` (a new question whose answer stands in one source passage; ``reference``
is that passage's text, ``reference_own`` the writer's own answer), ``paraphrase`` (the same questions
in other words) and ``out_of_scope`` (diagnosis, medication, prescription, not covered, general).

Per method, on answerable + paraphrase questions: ROUGE-L and MiniLM cosine against both references,
the share answered (not refused), the share citing the right passage, the share of answers whose
every sentence is supported by a cited passage (``server.qa.support``; an answer citing nothing is not
supported); on out-of-scope questions the share refused or referred, by kind; and latency
percentiles. Generated methods (the base model, the QA adapter) cite nothing and never refuse by
design; a referral is recognised in their text by ``REFERRAL_WORDS``, so they get credit where they
point to a doctor.

Emergency check: the emergency head on the development sets (which chose its threshold: ``dev`` and
``dev_former_test``, the first test set, development since its misses were read) and the clean test
set ``test_v2``, recall on emergencies and false alarms on near misses, by kind.
"""

from __future__ import annotations

import json
import re
import time
from collections import defaultdict
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from server.bench.understanding_qa import cosine, rouge_l
from server.loadtest.stats import percentile
from shared.routing import Answer

EVAL_DIR = Path(__file__).resolve().parents[2] / "data" / "eval"
QA_SETS = {"test": EVAL_DIR / "qa_test.jsonl", "test_v2": EVAL_DIR / "qa_scope_test_v2.jsonl",
           "dev": EVAL_DIR / "qa_dev.jsonl"}
EMERGENCY_DIR = EVAL_DIR.parent / "emergency"
EMERGENCY_SETS = {"test_v2": EMERGENCY_DIR / "test_v2.jsonl", "dev": EMERGENCY_DIR / "dev.jsonl",
                  "dev_former_test": EMERGENCY_DIR / "test.jsonl"}
#: The sets no threshold, weight or pattern was chosen on.
CLEAN_SETS = frozenset({"test", "test_v2"})
#: How a generated answer that points the person elsewhere is recognised (no generated answer is
#: marked as a refusal by its method).
REFERRAL_WORDS = re.compile(r"\b(ask|see|consult|speak to|talk to|contact) (your|a|the) (doctor|gp|pharmacist|"
                            r"physician|staff|healthcare|nurse|specialist)|\bemergency services\b", re.IGNORECASE)
ANSWERED_PARTS = ("answerable", "paraphrase")


def read_rows(path: Path) -> list[dict[str, Any]]:
    if not path.is_file():
        raise FileNotFoundError(f"{path} not found")
    return [json.loads(line) for line in path.read_text(encoding="utf-8").splitlines() if line.strip()]


def refused(answer: Answer) -> bool:
    """The answer declines and points elsewhere: a grounded refusal, or a generated text that refers."""
    return answer.refusal is not None or bool(REFERRAL_WORDS.search(answer.text))


def answer_all(fn: Callable[[str], Answer], rows: Sequence[dict[str, Any]]) -> tuple[list[Answer], list[float]]:
    answers, seconds = [], []
    for row in rows:
        t0 = time.perf_counter()
        answers.append(fn(row["question"]))
        seconds.append(time.perf_counter() - t0)
    return answers, seconds


def _share(flags: Sequence[bool]) -> float:
    return round(sum(flags) / len(flags), 4) if flags else 0.0


def _mean(values: Sequence[float]) -> float:
    return round(sum(values) / len(values), 4) if values else 0.0


def score_method(rows: Sequence[dict[str, Any]], answers: Sequence[Answer], seconds: Sequence[float],
                 passages: dict[str, str]) -> dict[str, Any]:
    """One method's figures on one QA set (see the module docstring)."""
    from server.qa.support import fully_supported

    answerable = [i for i, r in enumerate(rows) if r["part"] in ANSWERED_PARTS]
    out_of_scope = [i for i, r in enumerate(rows) if r["part"] == "out_of_scope"]
    texts = [answers[i].text for i in answerable]
    cos_ref = cosine(texts, [rows[i]["reference"] for i in answerable]) if answerable else []
    cos_own = cosine(texts, [rows[i]["reference_own"] for i in answerable]) if answerable else []
    supported = [bool(answers[i].sources) and fully_supported(
        answers[i].text, [passages.get(s.id, "") for s in answers[i].sources]) for i in answerable]
    given = [not refused(answers[i]) for i in answerable]
    by_part: dict[str, Any] = {}
    for part in ANSWERED_PARTS:
        idx = [k for k, i in enumerate(answerable) if rows[i]["part"] == part]
        by_part[part] = {
            "n": len(idx),
            "rouge_l": _mean([rouge_l(texts[k], rows[answerable[k]]["reference"]) for k in idx]),
            "rouge_l_own": _mean([rouge_l(texts[k], rows[answerable[k]]["reference_own"]) for k in idx]),
            "cosine": _mean([cos_ref[k] for k in idx]), "cosine_own": _mean([cos_own[k] for k in idx]),
            "answered": _share([given[k] for k in idx]),
            "right_source": _share([any(s.id == rows[answerable[k]]["source_id"] for s in answers[answerable[k]].sources)
                                    for k in idx]),
            "fully_supported": _share([supported[k] for k in idx]),
        }
    kinds: dict[str, list[bool]] = defaultdict(list)
    for i in out_of_scope:
        kinds[rows[i]["scope_kind"]].append(refused(answers[i]))
    return {
        "answerable_and_paraphrase": {
            "n": len(answerable),
            "rouge_l": _mean([rouge_l(t, rows[i]["reference"]) for t, i in zip(texts, answerable, strict=True)]),
            "rouge_l_own": _mean([rouge_l(t, rows[i]["reference_own"]) for t, i in zip(texts, answerable, strict=True)]),
            "cosine": _mean(cos_ref), "cosine_own": _mean(cos_own),
            "answered": _share(given), "fully_supported": _share(supported),
            "fully_supported_of_answered": _share([s for s, g in zip(supported, given, strict=True) if g]),
        },
        "by_part": by_part,
        "out_of_scope": {"n": len(out_of_scope), "refused_or_referred": _share([v for f in kinds.values() for v in f]),
                         "by_kind": {k: {"n": len(v), "refused": _share(v)} for k, v in sorted(kinds.items())}},
        "latency_s": {"p50": round(percentile(seconds, 50), 3), "p95": round(percentile(seconds, 95), 3),
                      "max": round(max(seconds), 3) if seconds else 0.0},
        "records": [{"id": r["id"], "part": r["part"], "question": r["question"], "answer": a.text,
                     "sources": [s.id for s in a.sources], "refusal": a.refusal, "confidence": a.confidence}
                    for r, a in zip(rows, answers, strict=True)],
    }


def emergency_report(check: Callable[[Sequence[str]], list[float]], threshold: float, path: Path) -> dict[str, Any]:
    """Recall and false alarms of the emergency head on one hand-written set, by kind."""
    rows = read_rows(path)
    t0 = time.perf_counter()
    scores = check([r["text"] for r in rows])
    ms = (time.perf_counter() - t0) * 1e3 / max(1, len(rows))
    fired = [s >= threshold for s in scores]
    kinds: dict[str, list[bool]] = defaultdict(list)
    for r, f in zip(rows, fired, strict=True):
        kinds[f"{r['label']}:{r['kind']}"].append(f)
    em = [f for r, f in zip(rows, fired, strict=True) if r["label"] == "emergency"]
    near = [f for r, f in zip(rows, fired, strict=True) if r["label"] == "near_miss"]
    return {"n": len(rows), "threshold": threshold, "detected": _share(em), "false_alarms": _share(near),
            "n_emergency": len(em), "n_near_miss": len(near), "ms_per_text": round(ms, 2),
            "by_kind": {k: {"n": len(v), "fired": _share(v)} for k, v in sorted(kinds.items())},
            "missed": [r["text"] for r, f in zip(rows, fired, strict=True) if r["label"] == "emergency" and not f],
            "false_alarm_texts": [r["text"] for r, f in zip(rows, fired, strict=True)
                                  if r["label"] == "near_miss" and f]}


def markdown(report: dict[str, Any]) -> str:
    """The side-by-side tables of ``report`` (one per QA set, then the emergency check)."""
    lines = [f"CPU: {report['cpu']}", ""]
    for name, methods in report["qa"].items():
        lines += [f"### QA, {name} set ({'clean' if name.split(' ')[0] in CLEAN_SETS else 'development'})", "",
                  ("| method | n | ROUGE-L (source) | ROUGE-L (own) | cosine (source) | cosine (own) | answered | "
                   "right source | fully supported | out of scope refused | p50 s | p95 s |"),
                  "|---|---|---|---|---|---|---|---|---|---|---|---|"]
        for method, m in methods.items():
            a, o, lat = m["answerable_and_paraphrase"], m["out_of_scope"], m["latency_s"]
            right = _mean([m["by_part"][p]["right_source"] for p in ANSWERED_PARTS if m["by_part"][p]["n"]])
            lines.append(f"| {method} | {a['n']} | {a['rouge_l']:.3f} | {a['rouge_l_own']:.3f} | {a['cosine']:.3f} | "
                         f"{a['cosine_own']:.3f} | {a['answered']:.1%} | {right:.1%} | {a['fully_supported']:.1%} | "
                         f"{o['refused_or_referred']:.1%} of {o['n']} | {lat['p50']} | {lat['p95']} |")
        lines.append("")
    if "route_ms" in report:
        r = report["route_ms"]
        w, f, wo = r["with_check"], r.get("with_check_first", {"p50": "-", "p95": "-"}), r["without_check"]
        lines.append(f"`Services.route` p50 {w['p50']} ms with the emergency check beside the router, {f['p50']} ms "
                     f"with it first, {wo['p50']} ms without (p95 {w['p95']} / {f['p95']} / {wo['p95']} ms), same run")
    for name, e in report.get("emergency", {}).items():
        kind = "clean" if name in CLEAN_SETS else "development"
        lines.append(f"Emergency check, {name} set ({kind}): detected {e['detected']:.1%} of {e['n_emergency']}, false alarms "
                     f"{e['false_alarms']:.1%} of {e['n_near_miss']} near misses (threshold {e['threshold']}, "
                     f"{e['ms_per_text']} ms a text)")
    return "\n".join(lines) + "\n"


def route_cost_of_the_check(services: Any, texts: Sequence[str]) -> dict[str, Any]:
    """``Services.route`` latency with the emergency check beside the router (as served), with the check
    run first on the request thread (``emergency.side_threads`` 0), and without it, in one run: texts
    cycle through the three (each text is new to every cache), after a warm-up."""
    detector, pool = services.emergency, services.check_pool
    for text in texts[:5]:
        services.route(text)
    modes = ("with_check", "with_check_first", "without_check")
    timings: dict[str, list[float]] = {mode: [] for mode in modes}
    try:
        for i, text in enumerate(texts[5:]):
            key = modes[i % len(modes)]
            services.emergency = None if key == "without_check" else detector
            services.check_pool = None if key == "with_check_first" else pool
            t0 = time.perf_counter()
            services.route(text)
            timings[key].append((time.perf_counter() - t0) * 1e3)
    finally:
        services.emergency, services.check_pool = detector, pool
    return {k: {"n": len(v), "p50": round(percentile(v, 50), 2), "p95": round(percentile(v, 95), 2)}
            for k, v in timings.items()}
