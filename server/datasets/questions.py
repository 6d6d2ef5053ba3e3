"""The Question Set (router training and evaluation): general instructions, medical questions and robot
commands, assembled from ../shared/data (permissive sets only) and the project's own files.

Classes: ``general`` (general-domain instructions), ``medical`` (ultrasound and medical questions,
including hard negatives that mention organs and symptoms but only ask for information) and ``robot``
(the Instruction Set's commands). The router split is 1,200 items, 400 per class, drawn from training
material only (the Instruction Set's train split for ``robot``); everything else is the test split.
"""

from __future__ import annotations

import gzip
import json
import random
from collections import Counter
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from server.datasets.instructions import PROJECT_DATA, DatasetError

CLASSES = ("general", "medical", "robot")
ROUTER_PER_CLASS = 400
#: Sizes drawn from the large public pools (the whole pool is used when smaller).
GENERAL_SIZE = 5000
MEDQUAD_SIZE = 4500
#: Only these folders may feed anything the project ships (see ../shared/data/README.md).
PERMISSIVE_GENERAL = ("alpaca_libre", "self_instruct", "arena_hard", "mt_bench")


def _jsonl(path: Path) -> Iterator[dict[str, Any]]:
    """Rows of a JSON-lines file; malformed lines are skipped (alpaca_libre v3 has one)."""
    opener = gzip.open if path.suffix == ".gz" else open
    with opener(path, "rt", encoding="utf-8") as fh:
        for line in fh:
            if line.strip():
                try:
                    yield json.loads(line)
                except json.JSONDecodeError:
                    continue


def general_rows(shared: Path) -> list[dict[str, Any]]:
    base = shared / "general_instructions"
    rows = []
    for v in (1, 2, 3):
        for r in _jsonl(base / "alpaca_libre" / f"alpaca_libre_tasks_v{v}.jsonl"):
            if r.get("status") == "ok":
                rows.append({"instruction": r["instruction"], "input": r.get("input", ""),
                             "output": r.get("output", ""), "origin": "alpaca_libre"})
    for name in ("seed_tasks.jsonl", "user_oriented_instructions.jsonl"):
        for r in _jsonl(base / "self_instruct" / name):
            inst = (r.get("instances") or [{}])[0]
            rows.append({"instruction": r["instruction"], "input": inst.get("input", ""),
                         "output": inst.get("output", ""), "origin": "self_instruct"})
    for name in ("arena-hard-v0.1_question.jsonl", "arena-hard-v2.0_question.jsonl"):
        for r in _jsonl(base / "arena_hard" / name):
            rows.append({"instruction": r["prompt"], "input": "", "output": "", "origin": "arena_hard"})
    for r in _jsonl(base / "mt_bench" / "question.jsonl"):
        rows.append({"instruction": r["turns"][0], "input": "", "output": "", "origin": "mt_bench"})
    return rows


def medquad_rows(shared: Path) -> list[dict[str, Any]]:
    rows = [{"instruction": r["question"], "input": "", "output": r["answer"], "origin": "medquad"}
            for r in _jsonl(shared / "medquad" / "medquad_answered.jsonl.gz")]
    return rows


def project_medical_rows(data_dir: Path) -> list[dict[str, Any]]:
    """The project's own ultrasound QA pairs and hard negatives: always kept whole."""
    qa = [{"instruction": r["question"], "input": "", "output": r["answer"], "origin": "uspilot_ultrasound_qa"}
          for r in _jsonl(data_dir / "questions" / "ultrasound_qa.jsonl")]
    negatives = [{"instruction": r["question"], "input": "", "output": r.get("answer", ""),
                  "origin": "uspilot_hard_negative"} for r in _jsonl(data_dir / "questions" / "hard_negatives.jsonl")]
    return qa + negatives


def _key(text: str) -> str:
    return " ".join(text.lower().split())


def build_question_set(shared: Path, instruction_rows: list[dict], data_dir: Path = PROJECT_DATA,
                       seed: int = 13) -> tuple[list[dict], dict]:
    if not (shared / "general_instructions").is_dir() or not (shared / "medquad").is_dir():
        raise DatasetError(f"{shared} does not look like ../shared/data (general_instructions/, medquad/ missing)")
    rng = random.Random(seed)
    general = general_rows(shared)
    rng.shuffle(general)
    medquad = medquad_rows(shared)
    rng.shuffle(medquad)
    pools = {
        "general": general[:GENERAL_SIZE],
        "medical": project_medical_rows(data_dir) + medquad[:MEDQUAD_SIZE],
        "robot": [{"instruction": r["instruction"], "input": "", "output": r["output"], "origin": "instruction_set",
                   "instruction_split": r["split"]} for r in instruction_rows],
    }
    seen: set[str] = set()
    rows: list[dict] = []
    for cls in CLASSES:
        for r in pools[cls]:
            if _key(r["instruction"]) in seen:
                continue
            seen.add(_key(r["instruction"]))
            rows.append({**r, "class": cls})
    # Router split: 400 per class from training material only.
    for cls in CLASSES:
        eligible = [r for r in rows if r["class"] == cls and r.get("instruction_split", "train") == "train"]
        for r in rng.sample(eligible, min(ROUTER_PER_CLASS, len(eligible))):
            r["split"] = "router_train"
    for n, r in enumerate(rows):
        r.setdefault("split", "test")
        r.pop("instruction_split", None)
        r["id"] = f"q-{n:05d}"
    rows = [{k: r[k] for k in ("id", "instruction", "input", "output", "class", "split", "origin")} for r in rows]
    stats = {"rows": len(rows), "by_class": dict(Counter(r["class"] for r in rows)),
             "by_split_class": dict(Counter(f"{r['split']}/{r['class']}" for r in rows)),
             "by_origin": dict(Counter(r["origin"] for r in rows))}
    return rows, stats
