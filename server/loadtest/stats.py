"""The arithmetic of a load test, as pure functions over plain numbers.

Percentiles use linear interpolation between the two nearest ranks, as numpy's default
(``method="linear"``): for ``n`` sorted values and ``q`` in [0, 100] the rank is ``q/100 * (n-1)``
and the result is ``v[floor] + (v[ceil] - v[floor]) * frac(rank)``. So p50 of [1, 2, 3, 4] is 2.5 and
p95 of 1..100 is 95.05.

Latency percentiles are taken over the successful requests (a 500 answered in 1 ms is not a fast
request; failures are counted by the error rate instead). Throughput is successful requests per second
over the measured window (from the first measured request's start to the last one's end); the error rate
is failed requests over all measured requests.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import asdict, dataclass

PERCENTILE_METHOD = "linear interpolation between closest ranks (numpy's default)"


def percentile(values: Iterable[float], q: float) -> float:
    """The ``q``-th percentile (0..100) of ``values`` by linear interpolation; raises on an empty input."""
    if not 0 <= q <= 100:
        raise ValueError(f"percentile must lie in [0, 100], got {q}")
    ordered = sorted(float(v) for v in values)
    if not ordered:
        raise ValueError("percentile of an empty sequence")
    rank = q / 100 * (len(ordered) - 1)
    lo, hi = math.floor(rank), math.ceil(rank)
    return ordered[lo] + (ordered[hi] - ordered[lo]) * (rank - lo)


def throughput(completed: int, window_s: float) -> float | None:
    """Requests per second over a window; ``None`` when the window is empty (nothing was measured)."""
    if completed < 0:
        raise ValueError("completed must be >= 0")
    if window_s <= 0:
        return None
    return completed / window_s


def error_rate(errors: int, total: int) -> float | None:
    """The share of failed requests; ``None`` when no request was measured."""
    if not 0 <= errors <= max(total, 0):
        raise ValueError(f"errors ({errors}) must lie in 0..total ({total})")
    if total == 0:
        return None
    return errors / total


@dataclass(frozen=True)
class Summary:
    """Latency of one series in ms."""

    count: int
    min: float | None
    mean: float | None
    p50: float | None
    p95: float | None
    p99: float | None
    max: float | None

    def to_json(self, digits: int = 3) -> dict[str, float | int | None]:
        return {k: (round(v, digits) if isinstance(v, float) else v) for k, v in asdict(self).items()}


def summarize(values: Sequence[float]) -> Summary:
    """count, min, mean, p50, p95, p99, max of a series (all ``None`` but count when it is empty)."""
    if not values:
        return Summary(0, None, None, None, None, None, None)
    return Summary(count=len(values), min=float(min(values)), mean=float(sum(values) / len(values)),
                   p50=percentile(values, 50), p95=percentile(values, 95), p99=percentile(values, 99),
                   max=float(max(values)))


def stage_summaries(timings: Iterable[Mapping[str, float]]) -> dict[str, Summary]:
    """One summary per stage key seen in any response's ``timings_ms``, in first-seen order.

    A stage's count is the number of responses that reported it (``publish`` appears only when a plan
    was executed, for instance); values that are not numbers are skipped.
    """
    series: dict[str, list[float]] = {}
    for t in timings:
        for stage, ms in t.items():
            if isinstance(ms, bool) or not isinstance(ms, (int, float)) or not math.isfinite(ms):
                continue
            series.setdefault(str(stage), []).append(float(ms))
    return {stage: summarize(vals) for stage, vals in series.items()}
