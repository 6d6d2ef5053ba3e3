"""The ``done`` hash: the agent's durable record of which steps completed, written before moving on.

Fields are ``f"{idempotency_key}:{step_index}"`` (a completed step, value = its JSON result) and
``f"{idempotency_key}:outcome"`` (the whole plan's outcome, written before the command is XACK'd). The
split after the last ':' is unambiguous because the suffix is always an integer or ``outcome``.
This record, not the consumer group, is what makes "a completed step is never executed twice" hold across
duplicate deliveries and crashes; the group only tells the agent what it had not finished acknowledging.

Retention: a daemon runs for months, so finished plans are forgotten after ``retention_s``. Each outcome
is indexed in a sorted set (``{hash}:finished``, member ``{key}|{n_steps}``, score = finish time); the
transaction that records an outcome also drops the fields of plans finished longer ago than that (a
bounded batch per call). Only finished plans are ever dropped, so recovery of an unfinished one stays
exact; and the retention is never shorter than the command age limit (DaemonConfig checks), so a
redelivered command whose record is gone is refused as stale rather than run again.
"""

from __future__ import annotations

import json
import time
from typing import Any

import redis

#: At most this many finished plans are forgotten per recorded outcome (keeps each transaction short).
PRUNE_BATCH = 50

# KEYS: done hash, finished index. ARGV: cutoff time, batch. Returns how many plans were forgotten.
_PRUNE_LUA = """
local old = redis.call('ZRANGEBYSCORE', KEYS[2], '-inf', ARGV[1], 'LIMIT', 0, tonumber(ARGV[2]))
for _, member in ipairs(old) do
  local sep = string.find(member, '|[^|]*$')
  local key = string.sub(member, 1, sep - 1)
  local n = tonumber(string.sub(member, sep + 1)) or 0
  local fields = {key .. ':outcome'}
  for i = 0, n - 1 do fields[#fields + 1] = key .. ':' .. i end
  redis.call('HDEL', KEYS[1], unpack(fields))
  redis.call('ZREM', KEYS[2], member)
end
return #old
"""


def step_field(key: str, step_index: int) -> str:
    return f"{key}:{step_index}"


def outcome_field(key: str) -> str:
    return f"{key}:outcome"


class DoneStore:
    def __init__(self, client: redis.Redis, hash_key: str, retention_s: float | None = None) -> None:
        self._r = client
        self.hash_key = hash_key
        self.index_key = f"{hash_key}:finished"
        self.retention_s = retention_s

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

    def record_outcome(self, key: str, outcome: dict[str, Any], n_steps: int, pipe: Any = None) -> None:
        """Write the plan's outcome and index it for retention (and forget plans older than that)."""
        target = pipe if pipe is not None else self._r.pipeline(transaction=True)
        now = time.time()
        target.hset(self.hash_key, outcome_field(key), json.dumps(outcome))
        target.zadd(self.index_key, {f"{key}|{n_steps}": now})
        if self.retention_s is not None:
            target.eval(_PRUNE_LUA, 2, self.hash_key, self.index_key, f"{now - self.retention_s:.6f}", PRUNE_BATCH)
        if pipe is None:
            target.execute()

    def outcome(self, key: str) -> dict[str, Any] | None:
        value = self._r.hget(self.hash_key, outcome_field(key))
        return None if value is None else json.loads(value)
