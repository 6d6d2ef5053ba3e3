"""A run's figures against a scenario's limits: one verdict per limit that is set (null limits are skipped).

A limit whose figure could not be measured (no successful request, so no p50) fails, and so does a run
that did not complete all its measured requests within ``--max-seconds``: figures from part of a run
are not evidence that the budget holds.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any, Literal

from server.loadtest.budget import Limits

#: limit field → (the run figure it bounds, whether the figure must stay at most or at least the limit)
LIMITS: dict[str, tuple[str, Literal["max", "min"]]] = {
    "p50_ms": ("p50_ms", "max"),
    "p95_ms": ("p95_ms", "max"),
    "min_throughput_rps": ("throughput_rps", "min"),
    "max_error_rate": ("error_rate", "max"),
}


@dataclass(frozen=True)
class Figures:
    """What a run measured, as the check needs it."""

    p50_ms: float | None
    p95_ms: float | None
    throughput_rps: float | None
    error_rate: float | None
    completed: int
    requested: int


@dataclass(frozen=True)
class LimitCheck:
    limit: str
    bound: Literal["max", "min"]
    limit_value: float
    measured: float | None
    passed: bool

    def describe(self) -> str:
        op = "<=" if self.bound == "max" else ">="
        got = "not measured" if self.measured is None else f"{self.measured:.4g}"
        return f"{self.limit}: measured {got}, limit {op} {self.limit_value:g}"

    def to_json(self) -> dict[str, Any]:
        return asdict(self)


def check(figures: Figures, limits: Limits) -> list[LimitCheck]:
    """One LimitCheck per limit that is set, plus ``completed`` when the run fell short of its count."""
    checks: list[LimitCheck] = []
    for name, (figure, bound) in LIMITS.items():
        limit = getattr(limits, name)
        if limit is None:
            continue
        measured = getattr(figures, figure)
        if measured is None:
            passed = False
        elif bound == "max":
            passed = measured <= limit
        else:
            passed = measured >= limit
        checks.append(LimitCheck(name, bound, float(limit), measured, passed))
    if figures.completed < figures.requested:
        checks.append(LimitCheck("completed_requests", "min", float(figures.requested), float(figures.completed),
                                 False))
    return checks


def passed(checks: list[LimitCheck]) -> bool:
    return all(c.passed for c in checks)
