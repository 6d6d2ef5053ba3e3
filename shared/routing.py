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
    #: True when the emergency check fired: the request is answered with emergency advice and a stop.
    emergency: bool = False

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


class Source(BaseModel):
    """A passage an answer was composed from: enough to find it again and to credit its authors."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    id: str
    title: str
    source: str
    licence: str
    url: str | None = None


class Refusal(StrEnum):
    """Why an answer declines to state facts, and points the person to someone who can."""

    medication = "medication"  # drug choice, dose, interactions, stopping a medicine
    diagnosis = "diagnosis"  # reading a person's own result or symptoms
    prescription = "prescription"  # prescribing, ordering tests, referring
    not_covered = "not_covered"  # the sources hold no passage that answers it
    emergency = "emergency"  # words of a medical emergency: call for help first


class Answer(BaseModel):
    """A spoken/written answer to a qa request, with what produced it and the passages it rests on.

    ``sources`` is empty for the generated methods (base model, adapters): nothing backs their words.
    ``refusal`` names why no facts were given; ``emergency`` is true when the emergency check fired."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    text: str
    adapter: str | None = None  # "base" when the base model answered without an adapter
    method: str
    sources: list[Source] = []
    refusal: Refusal | None = None
    emergency: bool = False
    #: The grounded path's retrieval score of the best passage (None for the generated methods).
    confidence: float | None = None
