"""The ``done`` hash: the agent's durable record of which steps completed, written before moving on.

Fields are ``f"{idempotency_key}:{step_index}"`` (a completed step, value = its JSON result) and
``f"{idempotency_key}:outcome"`` (the whole plan's outcome, written before the command is XACK'd). The
split after the last ':' is unambiguous because the suffix is always an integer or ``outcome``.
This record, not the consumer group, is what makes "a completed step is never executed twice" hold across
duplicate deliveries and crashes; the group only tells the agent what it had not finished acknowledging.
"""

from __future__ import annotations

import json
from typing import Any

import redis


def step_field(key: str, step_index: int) -> str:
    return f"{key}:{step_index}"


def outcome_field(key: str) -> str:
    return f"{key}:outcome"


class DoneStore:
    def __init__(self, client: redis.Redis, hash_key: str) -> None:
        self._r = client
        self.hash_key = hash_key

    def mark_step_done(self, key: str, step_index: int, result: dict[str, Any], pipe: Any = None) -> None:
        (pipe if pipe is not None else self._r).hset(self.hash_key, step_field(key, step_index), json.dumps(result))

    def done_steps(self, key: str, n_steps: int) -> dict[int, dict[str, Any]]:
        """Completed steps among 0..n_steps-1 with their stored results."""
        if n_steps <= 0:
            return {}
        values = self._r.hmget(self.hash_key, [step_field(key, i) for i in range(n_steps)])
        return {i: json.loads(v) for i, v in enumerate(values) if v is not None}

    def lookup(self, key: str, n_steps: int) -> tuple[dict[str, Any] | None, dict[int, dict[str, Any]]]:
        """The plan's outcome (None if not finished) and its completed steps, in one round trip."""
        pipe = self._r.pipeline(transaction=False)
        self.queue_lookup(pipe, key, n_steps)
        return self.parse_lookup(pipe.execute()[0])

    def queue_lookup(self, pipe: Any, key: str, n_steps: int) -> None:
        pipe.hmget(self.hash_key, [outcome_field(key), *(step_field(key, i) for i in range(n_steps))])

    @staticmethod
    def parse_lookup(values: list[Any]) -> tuple[dict[str, Any] | None, dict[int, dict[str, Any]]]:
        outcome = None if values[0] is None else json.loads(values[0])
        return outcome, {i: json.loads(v) for i, v in enumerate(values[1:]) if v is not None}

    def record_outcome(self, key: str, outcome: dict[str, Any], pipe: Any = None) -> None:
        (pipe if pipe is not None else self._r).hset(self.hash_key, outcome_field(key), json.dumps(outcome))

    def outcome(self, key: str) -> dict[str, Any] | None:
        value = self._r.hget(self.hash_key, outcome_field(key))
        return None if value is None else json.loads(value)
