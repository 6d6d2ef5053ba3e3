"""Planning samples (request, subtasks, ground-truth tool chain) from the datasets the planner learns on.

Three sources share one shape, :class:`PlanSample`:
- GNN4TaskPlan folders (UltraTool, TMDB): ``data.json`` (JSON lines), ``graph_desc.json``,
  ``split_ids.json``, optionally ``steps_masked.jsonl`` and ``folds_cv5.json``;
- TaskBench folders (huggingface, multimedia, dailylife): the same files in the same format, where a user
  has TaskBench's ``data.json`` (it is not shipped with ../shared);
- the project's Instruction Set on the ultrasound graph, split into train/val/test with seen and
  unseen organs.
"""

from __future__ import annotations

import json
import random
import re
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from itertools import pairwise
from pathlib import Path
from typing import Any

from server.datasets.organs import UNSEEN_ORGANS
from server.planner.subtasks import parse_subtasks
from shared.api_graph import ApiGraph
from shared.errors import GraphFormatError
from shared.graph_io import load_graph

#: "Step 3 ", "Step 3. ", "Step 3: " at the start of a ground-truth step.
_NUMBERING = re.compile(r"^\s*step\s*\d+\s*[.:)]?\s*", re.IGNORECASE)
#: The fraction of a training pool held out for early stopping and threshold calibration.
VAL_FRACTION = 0.1


class DatasetFormatError(ValueError):
    """A planning dataset that cannot be read; the message names the file and what is wrong."""


@dataclass(frozen=True)
class PlanSample:
    """One request with its ground truth: the tools in order and the links between them."""

    id: str
    request: str
    steps: tuple[str, ...]
    steps_masked: tuple[str, ...]
    nodes: tuple[str, ...]
    links: tuple[tuple[str, str], ...]
    #: Reporting group, e.g. "seen/direct", "unseen/symptom", "single", "chain".
    group: str = ""
    #: Ground-truth arguments per node where the dataset has them (the Instruction Set does).
    args: tuple[dict[str, Any], ...] = ()

    def subtasks(self, masked: bool) -> tuple[str, ...]:
        return self.steps_masked if masked else self.steps

    @property
    def aligned(self) -> bool:
        """True when subtask i asks for node i, so per-subtask supervision is exact."""
        return len(self.steps) == len(self.nodes)


@dataclass
class PlanDataset:
    """A graph, its samples and the splits a benchmark or training run uses."""

    name: str
    graph: ApiGraph
    samples: dict[str, PlanSample]
    test_ids: list[str]
    train_ids: list[str]
    val_ids: list[str]
    #: Cross-validation folds of test ids (TMDB has no training pool of its own).
    folds: list[list[str]] = field(default_factory=list)

    def take(self, ids: Iterable[str]) -> list[PlanSample]:
        return [self.samples[i] for i in ids]


def strip_numbering(step: str) -> str:
    return _NUMBERING.sub("", step, count=1).strip()


def mask_tool_names(step: str, tools: Sequence[str]) -> str:
    """The ``steps_masked`` rule of ../shared/data: drop "Call <tool> (to) ", then any tool name → "tool"."""
    text = step
    for name in sorted(tools, key=len, reverse=True):
        text = re.sub(rf"\bcall\s+{re.escape(name)}\s+(to\s+)?", "", text, flags=re.IGNORECASE)
    for name in sorted(tools, key=len, reverse=True):
        text = re.sub(rf"\b{re.escape(name)}\b", "tool", text)
    return text.strip()


def read_jsonl_objects(path: Path) -> list[dict[str, Any]]:
    try:
        lines = path.read_text(encoding="utf-8").split("\n")
    except OSError as exc:
        raise DatasetFormatError(f"cannot read {path}: {exc}") from None
    rows = []
    for number, line in enumerate(lines, 1):
        if not line.strip():
            continue
        try:
            row = json.loads(line)
        except json.JSONDecodeError as exc:
            raise DatasetFormatError(f"{path}:{number} is not valid JSON: {exc}") from None
        if not isinstance(row, dict):
            raise DatasetFormatError(f"{path}:{number} is not a JSON object")
        rows.append(row)
    return rows


def _read_json(path: Path) -> Any:
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError) as exc:
        raise DatasetFormatError(f"cannot read {path}: {exc}") from None


def _sample_from_taskbench_row(row: dict[str, Any], masked: list[str] | None, tools: Sequence[str],
                               path: Path) -> PlanSample:
    try:
        nodes = tuple(str(n["task"]) for n in row["task_nodes"])
        links = tuple((str(link["source"]), str(link["target"])) for link in row.get("task_links") or [])
        steps = tuple(strip_numbering(str(s)) for s in row.get("task_steps") or [])
        request = str(row["user_request"]).strip()
    except (KeyError, TypeError) as exc:
        raise DatasetFormatError(f"{path}: sample {row.get('id')!r} lacks a field: {exc!r}") from None
    if masked is None:
        masked = [mask_tool_names(s, tools) for s in steps]
    else:
        masked = [strip_numbering(s) for s in masked]
    return PlanSample(id=str(row["id"]), request=request, steps=steps, steps_masked=tuple(masked), nodes=nodes,
                      links=links, group=str(row.get("type") or ("single" if len(nodes) == 1 else "chain")))


def split_validation(ids: Sequence[str], seed: int = 0, fraction: float = VAL_FRACTION) -> tuple[list[str], list[str]]:
    """(train, val) from a training pool, by a seeded shuffle, so every run holds out the same samples."""
    pool = sorted(ids)
    random.Random(seed).shuffle(pool)
    n_val = max(1, round(len(pool) * fraction)) if len(pool) > 1 else 0
    return sorted(pool[n_val:]), sorted(pool[:n_val])


def load_taskplan_folder(folder: str | Path) -> PlanDataset:
    """A GNN4TaskPlan or TaskBench folder: samples, test ids, the training pool and (TMDB) CV folds."""
    folder = Path(folder)
    data_path = folder / "data.json"
    if not data_path.is_file():
        raise DatasetFormatError(f"{folder} has no data.json (TaskBench's ground truth must be fetched separately)")
    try:
        graph = load_graph(folder / "graph_desc.json", graph_id=folder.name)
    except GraphFormatError as exc:
        raise DatasetFormatError(str(exc)) from None
    tools = graph.names()
    masked_rows = {}
    if (folder / "steps_masked.jsonl").is_file():
        masked_rows = {str(r["id"]): list(r["task_steps_masked"]) for r in read_jsonl_objects(folder / "steps_masked.jsonl")}
    samples = {}
    for row in read_jsonl_objects(data_path):
        sample = _sample_from_taskbench_row(row, masked_rows.get(str(row.get("id"))), tools, data_path)
        samples[sample.id] = sample
    test_ids: list[str] = []
    if (folder / "split_ids.json").is_file():
        split = _read_json(folder / "split_ids.json").get("test_ids", {})
        groups = split.values() if isinstance(split, dict) else [split]
        test_ids = [str(i) for group in groups for i in group if str(i) in samples]
    test_set = set(test_ids)
    train_ids, val_ids = split_validation([i for i in samples if i not in test_set])
    folds: list[list[str]] = []
    if (folder / "folds_cv5.json").is_file():
        folds = [[str(i) for i in fold] for fold in _read_json(folder / "folds_cv5.json")["folds"]]
    return PlanDataset(name=folder.name, graph=graph, samples=samples, test_ids=test_ids, train_ids=train_ids,
                       val_ids=val_ids, folds=folds)


def instruction_group(row: dict[str, Any]) -> str:
    if row.get("kind") == "single" or not row.get("organ"):
        return "single"
    seen = "unseen" if row["organ"] in UNSEEN_ORGANS else "seen"
    return f"{seen}/{row.get('kind', 'direct')}"


def load_instruction_set(path: str | Path, graph: ApiGraph) -> PlanDataset:
    """The project's Instruction Set (``data/instructions/instruction_set.jsonl``) on the ultrasound graph."""
    path = Path(path)
    samples: dict[str, PlanSample] = {}
    splits: dict[str, list[str]] = {"train": [], "val": [], "test": []}
    for row in read_jsonl_objects(path):
        try:
            calls = row["api"]
            nodes = tuple(str(c["api"]) for c in calls)
            steps = tuple(parse_subtasks(str(row["output"]), limit=len(nodes) + 5))
            request = " ".join(str(row[k]).strip() for k in ("instruction", "input") if row.get(k))
        except (KeyError, TypeError) as exc:
            raise DatasetFormatError(f"{path}: row {row.get('id')!r} lacks a field: {exc!r}") from None
        sample = PlanSample(id=str(row["id"]), request=request, steps=steps,
                            steps_masked=tuple(mask_tool_names(s, graph.names()) for s in steps), nodes=nodes,
                            links=tuple(pairwise(nodes)), group=instruction_group(row),
                            args=tuple(dict(c.get("args") or {}) for c in calls))
        samples[sample.id] = sample
        splits.setdefault(str(row.get("split", "train")), []).append(sample.id)
    return PlanDataset(name="ultrasound", graph=graph, samples=samples, test_ids=splits["test"],
                       train_ids=splits["train"], val_ids=splits["val"])


def load_plan_dataset(path: str | Path, graph: ApiGraph | None = None) -> PlanDataset:
    """A dataset folder (GNN4TaskPlan/TaskBench) or an Instruction Set file (needs the ultrasound graph)."""
    path = Path(path)
    if path.is_dir():
        return load_taskplan_folder(path)
    if path.is_file():
        if graph is None:
            from shared.graph_io import load_shipped_graph

            graph = load_shipped_graph("ultrasound")
        return load_instruction_set(path, graph)
    raise DatasetFormatError(f"{path} is neither a dataset folder nor an Instruction Set file")
