"""What the intent router and the QA path return: small models the HTTP layer and the console share."""

from __future__ import annotations

import math
from enum import StrEnum

from pydantic import BaseModel, ConfigDict, field_validator

# Softmax outputs rounded for display rarely sum to exactly 1.
_SUM_TOLERANCE = 1e-3


class Intent(StrEnum):
    """Where a request goes: an answer (qa), a plan for the robot, or back to the user (unsure)."""

    qa = "qa"
    robot = "robot"
    unsure = "unsure"


class RouteResult(BaseModel):
    """The router's decision and the per-class probabilities behind it."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    intent: Intent
    scores: dict[str, float]
    adapter: str | None = None  # the adapter chosen for this request; "base" when none is applied
    method: str

    @field_validator("scores")
    @classmethod
    def _check_scores(cls, scores: dict[str, float]) -> dict[str, float]:
        if not scores:
            raise ValueError("scores must name at least one class")
        bad = {k: v for k, v in scores.items() if not (math.isfinite(v) and 0.0 <= v <= 1.0)}
        if bad:
            raise ValueError(f"scores must be probabilities in [0, 1], got {bad}")
        total = math.fsum(scores.values())
        if abs(total - 1.0) > _SUM_TOLERANCE:
            raise ValueError(f"scores must sum to 1 (within {_SUM_TOLERANCE}), got {total:.6f}")
        return scores


class Answer(BaseModel):
    """A spoken/written answer to a qa request, with what produced it."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    text: str
    adapter: str | None = None  # "base" when the base model answered without an adapter
    method: str
