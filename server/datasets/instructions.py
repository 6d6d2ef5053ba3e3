"""The Instruction Set: hand-written requests plus requests composed from hand-written parts, each with
its ground-truth API chain (valid on the graph), the robot adapter's target subtask text and a split.

Splits: bladder and pancreas appear only in test (unseen body parts). For the rest, a seeded,
stratified 70/10/20 train/val/test split. Then no val or test instruction may lie closer than 0.95
MiniLM cosine to any train instruction (nor a test one to a val one): such items are dropped.
"""

from __future__ import annotations

import json
import random
from collections import Counter, defaultdict
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from server.datasets.chains import SINGLE_APIS, ChainSpec, subtask_text, validated_chain
from server.datasets.compose import Composer, Draft
from server.datasets.organs import SEEN_ORGANS, UNSEEN_ORGANS
from shared.api_graph import ApiGraph

PROJECT_DATA = Path(__file__).resolve().parents[2] / "data"
MAX_COSINE = 0.95
SPLIT_FRACTIONS = (("train", 0.7), ("val", 0.1), ("test", 0.2))

#: How many composed drafts of each kind to add to the hand-written ones (before de-duplication).
COMPOSE_COUNTS = {"direct_seen": 120, "symptom_seen": 120, "finding_seen": 20, "partial_seen": 30,
                  "direct_unseen": 45, "symptom_unseen": 45, "finding_unseen": 10, "partial_unseen": 8, "single": 70}


class DatasetError(ValueError):
    """An input file of the dataset is malformed; the message names the file and line."""


@dataclass(frozen=True)
class Labelled:
    draft: Draft
    split: str


def load_handwritten(path: Path) -> list[Draft]:
    drafts = []
    for number, line in enumerate(path.read_text(encoding="utf-8").split("\n"), 1):
        if not line.strip():
            continue
        try:
            row = json.loads(line)
            spec = ChainSpec(kind=row["kind"], organ=row.get("organ"), side=row.get("side"),
                             extras=tuple(row.get("extras") or ()), department=row.get("department"),
                             api=row.get("api"), delta_n=row.get("delta_n"))
            drafts.append(Draft(row["instruction"].strip(), spec, row.get("register", "patient"), "handwritten"))
        except (json.JSONDecodeError, KeyError, TypeError, AttributeError) as exc:
            raise DatasetError(f"{path}:{number}: {exc}") from exc
    return drafts


def compose_drafts(parts: dict[str, Any], seed: int) -> list[Draft]:
    rng = random.Random(seed)
    composer = Composer(parts, rng)
    drafts: list[Draft] = []
    for organs, suffix in ((SEEN_ORGANS, "seen"), (UNSEEN_ORGANS, "unseen")):
        for organ in organs:
            drafts += [composer.examination(organ, "direct") for _ in range(COMPOSE_COUNTS[f"direct_{suffix}"])]
            drafts += [composer.examination(organ, "symptom") for _ in range(COMPOSE_COUNTS[f"symptom_{suffix}"])]
            findings = (composer.known_finding(organ) for _ in range(COMPOSE_COUNTS[f"finding_{suffix}"]))
            drafts += [d for d in findings if d is not None]
            drafts += [composer.partial(organ) for _ in range(COMPOSE_COUNTS[f"partial_{suffix}"])]
    for api in SINGLE_APIS:
        drafts += [composer.single(api) for _ in range(COMPOSE_COUNTS["single"])]
    return drafts


def _key(text: str) -> str:
    return " ".join(text.lower().split())


def unique(drafts: Iterable[Draft]) -> list[Draft]:
    """First occurrence of each text (case- and space-insensitive); hand-written ones come first."""
    seen, out = set(), []
    for d in drafts:
        if _key(d.text) not in seen:
            seen.add(_key(d.text))
            out.append(d)
    return out


def _stratum(d: Draft) -> tuple[str, str]:
    return d.spec.kind, d.spec.organ or d.spec.api or "-"


def assign_splits(drafts: list[Draft], seed: int) -> list[Labelled]:
    rng = random.Random(seed + 1)
    groups: dict[tuple[str, str], list[Draft]] = defaultdict(list)
    for d in drafts:
        groups[_stratum(d)].append(d)
    out = []
    for stratum in sorted(groups):
        members = groups[stratum]
        if stratum[1] in UNSEEN_ORGANS:
            out += [Labelled(d, "test") for d in members]
            continue
        rng.shuffle(members)
        n = len(members)
        n_train, n_val = round(n * SPLIT_FRACTIONS[0][1]), round(n * SPLIT_FRACTIONS[1][1])
        out += [Labelled(d, "train") for d in members[:n_train]]
        out += [Labelled(d, "val") for d in members[n_train:n_train + n_val]]
        out += [Labelled(d, "test") for d in members[n_train + n_val:]]
    return out


def drop_cross_split_neighbours(items: list[Labelled], threshold: float = MAX_COSINE) -> tuple[list[Labelled], int]:
    """Drop val items too close to train, and test items too close to train or val."""
    from server.llm.sentence_encoder import get_sentence_encoder

    encoder = get_sentence_encoder()
    kept = [i for i in items if i.split == "train"]
    dropped = 0
    for split in ("val", "test"):
        reference = encoder.encode([i.draft.text for i in kept])
        candidates = [i for i in items if i.split == split]
        if not candidates:
            continue
        sims = encoder.encode([i.draft.text for i in candidates]) @ reference.T
        closest = sims.max(dim=1).values
        for item, cos in zip(candidates, closest.tolist(), strict=True):
            if cos > threshold:
                dropped += 1
            else:
                kept.append(item)
    return kept, dropped


def to_row(index: int, item: Labelled, graph: ApiGraph) -> dict[str, Any]:
    d = item.draft
    chain = validated_chain(graph, d.spec, d.text)
    return {
        "id": f"ins-{index:05d}", "instruction": d.text, "input": "", "output": subtask_text(chain, d.spec),
        "api": [c.model_dump() for c in chain], "organ": d.spec.organ, "kind": d.spec.kind,
        "n_apis": len(chain), "split": item.split, "source": d.source, "register": d.register,
        "side": d.spec.side, "department": next((c.args["department"] for c in chain if c.api == "publish_report"),
                                                None),
    }


def build_instruction_set(graph: ApiGraph, data_dir: Path = PROJECT_DATA, seed: int = 13) -> tuple[list[dict], dict]:
    handwritten = load_handwritten(data_dir / "instructions" / "handwritten.jsonl")
    parts = json.loads((data_dir / "instructions" / "parts.json").read_text(encoding="utf-8"))
    drafts = unique([*handwritten, *compose_drafts(parts, seed)])
    kept, dropped = drop_cross_split_neighbours(assign_splits(drafts, seed))
    order = {"train": 0, "val": 1, "test": 2}
    kept.sort(key=lambda i: (order[i.split], i.draft.source != "handwritten", _key(i.draft.text)))
    rows = [to_row(n, item, graph) for n, item in enumerate(kept)]
    stats = {"drafts": len(drafts), "dropped_near_duplicates": dropped, "rows": len(rows),
             "by_split": dict(Counter(r["split"] for r in rows)), "by_kind": dict(Counter(r["kind"] for r in rows)),
             "by_source": dict(Counter(r["source"] for r in rows)),
             "n_apis": dict(sorted(Counter(r["n_apis"] for r in rows).items()))}
    return rows, stats
