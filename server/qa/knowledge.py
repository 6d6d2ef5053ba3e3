"""The passages a grounded answer may cite: the project's reviewed ultrasound answers and MedQuAD.

Two sources, both shipped in the project so /answer runs without ../shared:

* ``data/questions/ultrasound_qa.jsonl`` — 718 ultrasound question–answer pairs written for the project
  (licence: the project's). Each pair is one passage, cited as ``usqa:<line>``.
* ``data/knowledge/medquad.jsonl`` — the MedQuAD pairs about ultrasound or the nine scanned organs
  (NIH consumer-health answers, CC BY 4.0, derived by ``uspilot data knowledge``), cited as
  ``medquad:<qid>`` with the NIH page it came from.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

from server.project_paths import resolve_project_path

ULTRASOUND_QA = Path("data/questions/ultrasound_qa.jsonl")
MEDQUAD = Path("data/knowledge/medquad.jsonl")
PROJECT_LICENCE = "Apache-2.0"
MEDQUAD_LICENCE = "CC BY 4.0"


class KnowledgeError(ValueError):
    """A knowledge file is missing or unreadable."""


@dataclass(frozen=True)
class Passage:
    """One citable unit: the question it answers, the answer text, and who wrote it under what licence."""

    id: str
    title: str
    question: str
    text: str
    source: str
    licence: str
    url: str | None = None


def _jsonl(path: Path) -> list[dict]:
    if not path.is_file():
        raise KnowledgeError(f"{path} not found: the grounded answers need the shipped knowledge files "
                             "(`uspilot data knowledge` rebuilds data/knowledge/medquad.jsonl)")
    try:
        return [json.loads(line) for line in path.read_text(encoding="utf-8").splitlines() if line.strip()]
    except (OSError, json.JSONDecodeError) as exc:
        raise KnowledgeError(f"{path}: {exc}") from None


def ultrasound_passages(path: Path) -> list[Passage]:
    """The project's ultrasound answers; ``usqa:N`` is the 0-based line of the pair in the file."""
    return [Passage(id=f"usqa:{i}", title=row["question"], question=row["question"], text=row["answer"],
                    source="USPilot ultrasound QA", licence=PROJECT_LICENCE)
            for i, row in enumerate(_jsonl(path))]


def medquad_passages(path: Path) -> list[Passage]:
    """MedQuAD pairs, titled by their focus and NIH source (the attribution CC BY asks for).

    MedQuAD reuses 19 qids across documents (``0000101-1`` is both a gallstones and an artery-disease
    pair), so a repeated qid is cited as ``medquad:<qid>#2``, ``#3``: every id names one passage."""
    seen: dict[str, int] = {}
    out = []
    for row in _jsonl(path):
        qid = str(row["qid"])
        seen[qid] = seen.get(qid, 0) + 1
        pid = f"medquad:{qid}" if seen[qid] == 1 else f"medquad:{qid}#{seen[qid]}"
        out.append(Passage(id=pid, title=f"{row['focus']} ({row['source']}, via MedQuAD)", question=row["question"],
                           text=row["answer"], source=f"MedQuAD / {row['source']}", licence=MEDQUAD_LICENCE,
                           url=row.get("url")))
    return out


def load_knowledge(ultrasound_qa: Path = ULTRASOUND_QA, medquad: Path = MEDQUAD) -> list[Passage]:
    """Every citable passage, the project's first (they win ties: they were written for this service)."""
    return ultrasound_passages(resolve_project_path(ultrasound_qa)) + medquad_passages(resolve_project_path(medquad))
