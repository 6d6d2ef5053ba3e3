"""``uspilot data build``: writes the datasets reproducibly and prints a checksum of each file.

The Instruction Set is built from the project's own files only and is committed
(``data/instructions/instruction_set.jsonl``); the Question Set derives from ../shared/data and is
written to ``data/build/`` (not committed). The same seed gives byte-identical files.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

from server.datasets.instructions import PROJECT_DATA, build_instruction_set
from server.datasets.questions import build_question_set
from shared.api_graph import ApiGraph

INSTRUCTION_SET = "instruction_set.jsonl"
QUESTION_SET = "question_set.jsonl"


def write_jsonl(rows: list[dict], path: Path) -> str:
    """Write ``rows`` (one compact JSON object a line, keys in a fixed order) and return its sha256."""
    path.parent.mkdir(parents=True, exist_ok=True)
    text = "".join(json.dumps(r, ensure_ascii=False) + "\n" for r in rows)
    path.write_text(text, encoding="utf-8")
    return hashlib.sha256(text.encode("utf-8")).hexdigest()


def build_all(graph: ApiGraph, *, shared: Path | None, instructions_out: Path, questions_out: Path,
              seed: int = 13, data_dir: Path = PROJECT_DATA) -> dict:
    import torch

    torch.set_num_threads(1)  # embeddings (and so near-duplicate decisions) identical run to run
    rows, stats = build_instruction_set(graph, data_dir, seed)
    report = {"instruction_set": {"path": str(instructions_out / INSTRUCTION_SET),
                                  "sha256": write_jsonl(rows, instructions_out / INSTRUCTION_SET), **stats}}
    if shared is not None:
        questions, qstats = build_question_set(shared, rows, data_dir, seed)
        report["question_set"] = {"path": str(questions_out / QUESTION_SET),
                                  "sha256": write_jsonl(questions, questions_out / QUESTION_SET), **qstats}
    return report
