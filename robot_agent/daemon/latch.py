"""The stop latch: one Redis key per robot that refuses all motion until a named person acknowledges it.

Two things latch it. An **e-stop** (the operator's button, a spoken "stop") halts the arm in place; a
**protective stop** (the independent limiter tripped: force ceiling, speed near the patient, watchdog)
has already lifted the probe off the skin. After either, the cause must be looked at by a person before
the arm moves again -- a protective stop that a new plan silently clears would let the same fault press on
the patient a second time. So both persist at ``{prefix}:{robot_id}:estop`` (a crash-restart of the agent
does not clear them), and the agent refuses every command while the key exists.

The only way to clear it is :func:`reset_latch`: the operator's name and a note go into the robot's audit
stream together with the latch record they cleared, in one transaction, so the trail shows who
acknowledged which stop and when. It is run on the robot PC (``uspilot agent --reset-estop --operator
NAME``), not over the server's HTTP API: acknowledging a stop is meant to happen where the patient and
the arm can be seen.
"""

from __future__ import annotations

import json
import time
from typing import Any

import redis

from shared.latch import LatchKind, describe_latch, latch_record

__all__ = ["LatchKind", "LatchResetError", "describe_latch", "latch_record", "reset_latch", "set_latch"]
#: Longest operator name / note kept in the audit entry (a name, not an essay).
MAX_OPERATOR_CHARS = 120
MAX_NOTE_CHARS = 1000

# KEYS: latch key, audit stream. ARGV: audit maxlen, operator, note, time.
# Returns the cleared latch record, or nil when none was set (then nothing is audited).
_RESET_LUA = """
local old = redis.call('GET', KEYS[1])
if not old then return nil end
redis.call('DEL', KEYS[1])
redis.call('XADD', KEYS[2], 'MAXLEN', '~', ARGV[1], '*', 'verdict', 'latch_reset', 'at', ARGV[4],
           'operator', ARGV[2], 'note', ARGV[3], 'latch', old)
return old
"""


class LatchResetError(ValueError):
    """The reset request itself is unusable (no operator named); nothing was cleared."""


def set_latch(client: redis.Redis | Any, key: str, kind: LatchKind, reason: str, **extra: Any) -> None:
    """Latch (or keep latched). An existing latch is not overwritten: the first cause is the one to see."""
    client.set(key, latch_record(kind, reason, **extra), nx=True)


def reset_latch(client: redis.Redis, key: str, audit_stream: str, *, operator: str, note: str,
                audit_maxlen: int) -> dict[str, Any] | None:
    """Clear the latch as ``operator``; returns the record cleared, or None if none was set.

    Raises :class:`LatchResetError` when no operator is named: an anonymous acknowledgement is not one.
    """
    who = " ".join(operator.split())[:MAX_OPERATOR_CHARS]
    if not who:
        raise LatchResetError("name the person acknowledging the stop (--operator NAME); the reset is audited")
    old = client.eval(_RESET_LUA, 2, key, audit_stream, audit_maxlen, who, note[:MAX_NOTE_CHARS],
                      f"{time.time():.6f}")
    if old is None:
        return None
    text = old.decode(errors="replace") if isinstance(old, bytes) else str(old)
    try:
        record = json.loads(text)
    except ValueError:
        record = {"reason": text}
    return record if isinstance(record, dict) else {"reason": text}
