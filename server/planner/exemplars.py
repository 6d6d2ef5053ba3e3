"""Worked examples for the decomposition prompt, retrieved per request from the Instruction Set's train split.

Why: a 135M model decomposes by copying its examples. With four fixed examples it copied their shape onto
every request: "save images", "measure", Doppler or "then home" were dropped because no example had
them, and the linear probe of the carotid example was copied onto abdomens. Showing instead the training
requests nearest to this one (MiniLM cosine) puts a decomposition of the same shape right above the
request. Only the train split is indexed, so the evaluation requests (test split) and the unseen organs
(test split only) never see their own answers.
"""

from __future__ import annotations

from collections.abc import Collection, Sequence
from dataclasses import dataclass
from pathlib import Path

import torch

from server.planner.llmeg.features import CachedFeatures
from server.planner.samples import DatasetFormatError, read_jsonl_objects
from server.planner.subtasks import STEP_OPENING

#: The split the examples come from: the one the planner and adapters were trained on.
EXEMPLAR_SPLIT = "train"


class ExemplarError(ValueError):
    """The exemplar file is missing, unreadable, or holds no usable train rows."""


@dataclass(frozen=True)
class Exemplar:
    request: str
    #: The whole "Step 1. … Step N. Done" text, as ``decomposition_prompt`` shows an example.
    steps: str


def read_exemplars(path: Path, split: str = EXEMPLAR_SPLIT, skip_single: Collection[str] = ()) -> list[Exemplar]:
    """The (request, step text) pairs of one split of an Instruction Set file, in file order.

    ``skip_single``: APIs whose one-step chains are left out. The planner passes the live controls: the
    live check has already ruled them out for any request that reaches the decomposition, and shown
    as the nearest example "That hurts → decrease the force" turned a symptom ("I couldn't feel my
    hand") into a force change.
    """
    if not path.is_file():
        raise ExemplarError(f"{path} not found: the decomposition examples come from the Instruction Set "
                            "(`uspilot data build`), or set USPILOT_PLANNER__DECOMPOSE_SHOTS=fixed")
    try:
        rows = read_jsonl_objects(path)
    except DatasetFormatError as exc:
        raise ExemplarError(str(exc)) from None
    out: list[Exemplar] = []
    for row in rows:
        steps = str(row.get("output", "")).strip()
        if row.get("split") != split or not row.get("instruction") or not steps.startswith(STEP_OPENING):
            continue
        chain = [c.get("api") for c in row.get("api") or [] if isinstance(c, dict)]
        if len(chain) == 1 and chain[0] in skip_single:
            continue
        out.append(Exemplar(request=str(row["instruction"]).strip(), steps=steps))
    if not out:
        raise ExemplarError(f"{path} holds no {split!r} rows with an instruction and a 'Step 1. …' output")
    return out


class ExemplarIndex:
    """The nearest training requests to a new one, with their decompositions."""

    def __init__(self, exemplars: Sequence[Exemplar], features: CachedFeatures) -> None:
        self.exemplars = list(exemplars)
        self.features = features
        # The dataset's vectors go into the feature cache (remember=True): one encoding, then a disk read.
        self._vectors = torch.nn.functional.normalize(features.encode([e.request for e in self.exemplars]), dim=-1)

    @classmethod
    def from_file(cls, path: Path, features: CachedFeatures, split: str = EXEMPLAR_SPLIT,
                  skip_single: Collection[str] = ()) -> ExemplarIndex:
        return cls(read_exemplars(path, split, skip_single), features)

    def nearest(self, request: str, k: int) -> list[Exemplar]:
        """The ``k`` most similar exemplars, least similar first: the model copies the most recent example,
        so the closest one sits right above the request. A request that is itself an exemplar (same text) is
        skipped, so an index never hands a request its own answer."""
        query = torch.nn.functional.normalize(self.features.encode([request], remember=False), dim=-1)[0]
        scores = self._vectors @ query
        wanted = request.strip()
        order = [i for i in torch.argsort(scores, descending=True).tolist() if self.exemplars[i].request != wanted]
        return [self.exemplars[i] for i in reversed(order[:k])]
