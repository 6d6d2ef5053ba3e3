"""The paper's success-rate table: the whole pipeline on the Instruction Set's evaluation requests.

A request succeeds when ``Services.plan`` (live check → router → decomposition → LLMEG selection →
validation) returns a valid plan whose API chain is the ground truth, exactly and in order. The stricter
"exact with arguments" also needs every step's arguments equal to the ground truth's. A request the
router sends to QA or abstains on fails (it produced no chain), as in the paper.

Groups follow the paper: direct command and symptom description for each seen organ, the same for the
two unseen organs (``server.datasets.organs.UNSEEN_ORGANS``: they appear only in the test split), and the
single-API commands (the Instruction Set's ``kind == "single"``, e.g. "a bit firmer").
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path
from typing import Any

from server.datasets.organs import SEEN_ORGANS, UNSEEN_ORGANS
from server.planner.samples import instruction_group

INSTRUCTION_SET = Path(__file__).resolve().parents[2] / "data" / "instructions" / "instruction_set.jsonl"
#: The table's rows, in the paper's order.
GROUPS = ("seen/direct", "seen/symptom", "unseen/direct", "unseen/symptom", "single")
#: The paper's success rates, for the comparison column.
PAPER = {"seen/direct": 0.95, "seen/symptom": 0.785, "unseen/direct": 0.714, "unseen/symptom": 0.257, "single": 0.99}
EVAL_SPLIT = "test"


def success_group(row: dict[str, Any]) -> str:
    """The paper's group of one Instruction Set row (the planner bench's own grouping)."""
    return instruction_group(row)


def load_rows(path: Path = INSTRUCTION_SET, split: str = EVAL_SPLIT) -> list[dict[str, Any]]:
    if not path.is_file():
        raise FileNotFoundError(f"{path} not found: build it with `uspilot data build`")
    rows = [json.loads(line) for line in path.read_text(encoding="utf-8").split("\n") if line.strip()]
    return [r for r in rows if r.get("split") == split]


def select(rows: Sequence[dict[str, Any]], limit: int | None, skip: int = 0) -> dict[str, list[dict[str, Any]]]:
    """Rows by group; with ``limit``, the first ``limit`` of each group taken round-robin over its organs,
    so a short run still covers every organ (the file's order is fixed, so the choice is reproducible).
    ``skip``: the first ``skip`` of that round-robin order are passed over (``skip=40, limit=40`` is the
    next 40 of each group after the default run's)."""
    by_group: dict[str, dict[str, list[dict[str, Any]]]] = {g: {} for g in GROUPS}
    for row in rows:
        group = success_group(row)
        by_group.setdefault(group, {}).setdefault(row.get("organ") or "-", []).append(row)
    out: dict[str, list[dict[str, Any]]] = {}
    for group, organs in by_group.items():
        queues = [list(reversed(organs[o])) for o in sorted(organs)]
        picked: list[dict[str, Any]] = []
        want = None if limit is None else skip + limit
        while any(queues) and (want is None or len(picked) < want):
            for q in queues:
                if q and (want is None or len(picked) < want):
                    picked.append(q.pop())
        out[group] = picked[skip:]
    return out


def chain(calls: Iterable[Any]) -> list[str]:
    return [c["api"] if isinstance(c, dict) else c.api for c in calls]


def chain_with_args(calls: Iterable[Any]) -> list[tuple[str, dict]]:
    return [(c["api"], dict(c.get("args") or {})) if isinstance(c, dict) else (c.api, dict(c.args)) for c in calls]


def judge(row: dict[str, Any], result_json: dict[str, Any]) -> dict[str, Any]:
    """One request's record: what came out, and whether it is the ground truth (APIs; APIs and args)."""
    got = result_json.get("steps") or []
    ok = result_json.get("intent") == "robot" and bool(result_json.get("valid")) and bool(got)
    exact = ok and chain(got) == chain(row["api"])
    return {"id": row["id"], "group": success_group(row), "organ": row.get("organ"), "text": row["instruction"],
            "intent": result_json.get("intent"), "valid": bool(result_json.get("valid")),
            "want": chain(row["api"]), "got": chain(got), "exact": exact,
            "want_args": [a for _, a in chain_with_args(row["api"])], "got_args": [a for _, a in chain_with_args(got)],
            "exact_args": exact and chain_with_args(got) == chain_with_args(row["api"])}


def summarise(records: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Success rates by group, and by organ inside each organ group."""
    groups: dict[str, Any] = {}
    for group in GROUPS:
        recs = [r for r in records if r["group"] == group]
        if not recs:
            continue
        entry: dict[str, Any] = {"n": len(recs), "success": _rate(recs, "exact"),
                                 "success_with_args": _rate(recs, "exact_args"), "paper": PAPER[group],
                                 "routed_robot": round(sum(r["intent"] == "robot" for r in recs) / len(recs), 4)}
        if group != "single":
            organs = SEEN_ORGANS if group.startswith("seen") else UNSEEN_ORGANS
            entry["by_organ"] = {o: {"n": len(rs), "success": _rate(rs, "exact"),
                                     "success_with_args": _rate(rs, "exact_args")}
                                 for o in organs if (rs := [r for r in recs if r["organ"] == o])}
        groups[group] = entry
    return {"n": len(records), "success": _rate(records, "exact"), "success_with_args": _rate(records, "exact_args"),
            "groups": groups}


def _rate(recs: Sequence[dict[str, Any]], key: str) -> float:
    return round(sum(bool(r[key]) for r in recs) / len(recs), 4) if recs else 0.0


def run_success(plan: Callable[[str], dict[str, Any]], rows: Sequence[dict[str, Any]], *, limit: int | None = None,
                skip: int = 0, records_path: Path | None = None, progress: Callable[[str], None] | None = None) -> dict[str, Any]:
    """Plan every selected request with ``plan`` (``lambda t: services.plan(t).to_json()``) and score it.

    ``records_path`` gets one JSON line per request as it finishes, so a long run can be followed (and a
    cut-short run still leaves its records). Groups are interleaved so a partial run covers all of them.
    """
    chosen = select(rows, limit, skip)
    order = [g for g in GROUPS if chosen.get(g)]
    queue = [chosen[g][i] for i in range(max((len(chosen[g]) for g in order), default=0)) for g in order
             if i < len(chosen[g])]
    records = []
    sink = records_path.open("w", encoding="utf-8") if records_path else None
    t_start = time.perf_counter()
    try:
        for k, row in enumerate(queue, 1):
            t0 = time.perf_counter()
            rec = judge(row, plan(row["instruction"]))
            rec["seconds"] = round(time.perf_counter() - t0, 2)
            records.append(rec)
            if sink:
                sink.write(json.dumps(rec, ensure_ascii=False) + "\n")
                sink.flush()
            if progress:
                progress(f"[{k}/{len(queue)}] {rec['group']} {'ok' if rec['exact'] else 'FAIL'} {rec['seconds']} s")
    finally:
        if sink:
            sink.close()
    report = summarise(records)
    report.update({"limit_per_group": limit, "skip_per_group": skip, "split": EVAL_SPLIT,
                   "seconds": round(time.perf_counter() - t_start, 1),
                   "records": records})
    return report
