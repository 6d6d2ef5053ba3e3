"""The append-only audit stream: who asked what, how it was routed and planned, who approved it,
what went to which robot, and how it ended.

One Redis stream, ``{prefix}:audit``, written only with XADD and never trimmed by the server (give the
server's Redis ACL user no XTRIM/XDEL/DEL on it; archive it elsewhere if it must shrink). Writing an
entry never blocks or fails a request: an unreachable Redis is logged, and the request goes on.
"""

from __future__ import annotations

import json
import logging
import time
from typing import Any, Literal

import redis
import redis.asyncio as aioredis

from server.observability.logs import request_id_var

AuditKind = Literal["request", "route", "plan", "answer", "approval", "execution", "control", "outcome", "refused",
                    "report-signed"]
log = logging.getLogger(__name__)


def audit_stream(prefix: str) -> str:
    return f"{prefix}:audit"


def open_sessions_key(prefix: str) -> str:
    """Sessions started here whose outcome is not yet audited (a sorted set scored by start time)."""
    return f"{prefix}:audit:open"


class AuditLog:
    def __init__(self, client: aioredis.Redis, prefix: str, enabled: bool = True) -> None:
        self.redis = client
        self.prefix = prefix
        self.stream = audit_stream(prefix)
        self.enabled = enabled

    @staticmethod
    def fields(kind: AuditKind, principal: str | None, body: dict[str, Any]) -> dict[str, str]:
        """One entry's fields, for :meth:`record_many` and for a caller that must write the entry in the
        same transaction as what it records (a report's signature and its publication)."""
        return {"v": "1", "kind": kind, "at": f"{time.time():.6f}", "request_id": request_id_var.get(),
                "principal": principal or "-", "body": json.dumps(body, default=str)}

    async def record(self, kind: AuditKind, principal: str | None = None, **body: Any) -> str | None:
        """XADD one entry; its id, or None when auditing is off or Redis is unreachable."""
        ids = await self.record_many([(kind, body)], principal)
        return ids[0] if ids else None

    async def record_many(self, entries: list[tuple[AuditKind, dict[str, Any]]], principal: str | None = None
                          ) -> list[str]:
        """Several entries in order, in one round trip (a request that has no side effects is audited
        once it is answered: its request and its outcome together)."""
        if not self.enabled or not entries:
            return []
        try:
            async with self.redis.pipeline(transaction=False) as pipe:
                for kind, body in entries:
                    pipe.xadd(self.stream, self.fields(kind, principal, body))
                ids = await pipe.execute()
        except redis.RedisError as exc:
            log.error("audit entries %s not written: %s", [k for k, _ in entries], exc)
            return []
        return [i.decode() if isinstance(i, bytes) else str(i) for i in ids]

    async def session_started(self, session_id: str) -> None:
        try:
            await self.redis.zadd(open_sessions_key(self.prefix), {session_id: time.time()})
        except redis.RedisError as exc:
            log.error("session %s not registered for outcome audit: %s", session_id, exc)

    async def open_sessions(self) -> list[str]:
        raw = await self.redis.zrange(open_sessions_key(self.prefix), 0, -1)
        return [s.decode() if isinstance(s, bytes) else s for s in raw]

    async def claim_outcome(self, session_id: str) -> bool:
        """True for exactly one caller per session, even with several server replicas polling."""
        return bool(await self.redis.zrem(open_sessions_key(self.prefix), session_id))


def decode_audit(fields: dict) -> dict[str, Any]:
    """An audit entry as a dict (the body parsed), for readers and tests."""
    f = {(k.decode() if isinstance(k, bytes) else k): (v.decode() if isinstance(v, bytes) else v)
         for k, v in fields.items()}
    f["body"] = json.loads(f.get("body", "{}"))
    return f
