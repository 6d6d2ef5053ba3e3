"""The stop latch's record: what the robot PC writes at ``StreamNames.latch`` and the server reads.

Both sides read it (the agent refuses motion while it exists; the server refuses ``/execute`` and shows it
on the robot's status), so its format lives in the wire contract. Writing and clearing it is the robot
side's job (robot_agent/daemon/latch.py).
"""

from __future__ import annotations

import json
import time
from typing import Any, Literal

LatchKind = Literal["estop", "protective_stop"]
#: How each kind reads in refusals, logs and the console.
KIND_WORDS: dict[str, str] = {"estop": "e-stop", "protective_stop": "protective stop"}


def latch_record(kind: LatchKind, reason: str, **extra: Any) -> str:
    """The JSON stored in the latch key: what latched it, why and when."""
    return json.dumps({"kind": kind, "reason": reason, "at": round(time.time(), 3), **extra})


def describe_latch(raw: bytes | str | None) -> str:
    """A latch record in words, for refusals and logs ("protective stop: force 21.3 N above ...")."""
    if raw is None:
        return ""
    text = raw.decode(errors="replace") if isinstance(raw, bytes) else raw
    try:
        record = json.loads(text)
    except ValueError:
        return text[:500]
    if not isinstance(record, dict):
        return text[:500]
    return f"{KIND_WORDS[latch_kind(record)]}: {record.get('reason') or 'no reason given'}"


def latch_kind(record: dict[str, Any]) -> LatchKind:
    """The record's kind; records written before kinds existed were e-stops."""
    return "protective_stop" if record.get("kind") == "protective_stop" else "estop"
