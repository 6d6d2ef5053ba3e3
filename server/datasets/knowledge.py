"""``uspilot data knowledge``: the MedQuAD passages /answer may cite, derived from ../shared/data.

MedQuAD (NIH consumer-health QA, CC BY 4.0) is shipped as a derived subset, with attribution in
``data/knowledge/ATTRIBUTION.md``: the product runs without ../shared, and the licence allows
redistribution with attribution. Only the pairs about ultrasound or one of the nine organs the cell
scans are kept (the subset ../shared already tags), with just the fields an answer cites.
"""

from __future__ import annotations

import json
from pathlib import Path

from server.datasets.build import write_jsonl

#: The tagged subset in ../shared/data (pairs that mention ultrasound or one of the nine organs).
MEDQUAD_SUBSET = Path("medquad") / "medquad_ultrasound_organ.jsonl"
#: Where the derived passages are written in the project (committed).
MEDQUAD_OUT = Path("data") / "knowledge" / "medquad.jsonl"
#: The fields a passage keeps: enough to cite it (qid, source, url) and to answer from it.
KEPT_FIELDS = ("qid", "source", "url", "focus", "qtype", "question", "answer")


def build_medquad_passages(shared: Path, out: Path) -> dict:
    """Write the kept MedQuAD rows (file order, answered rows only) and return their count and sha256."""
    src = shared / MEDQUAD_SUBSET
    if not src.is_file():
        raise FileNotFoundError(f"{src} not found: pass --shared pointing at ../shared/data")
    rows = []
    for line in src.read_text(encoding="utf-8").splitlines():
        row = json.loads(line)
        if str(row.get("answer", "")).strip():
            rows.append({k: row.get(k) for k in KEPT_FIELDS})
    return {"path": str(out), "rows": len(rows), "sha256": write_jsonl(rows, out)}
