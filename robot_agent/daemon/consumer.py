"""The consumer-group side of the command stream: group creation, new entries, recovery, acknowledgement.

Delivery is at-least-once (an entry stays in the group's pending list until XACK), so every entry the
agent sees may be a redelivery; the done hash decides what has already happened.
"""

from __future__ import annotations

import logging
from collections.abc import Iterator
from typing import Any

import redis

log = logging.getLogger(__name__)

Entry = tuple[str, dict[bytes, bytes]]


def _id(raw: bytes | str) -> str:
    return raw.decode() if isinstance(raw, bytes) else raw


class CommandConsumer:
    def __init__(self, client: redis.Redis, *, stream: str, group: str, consumer: str) -> None:
        self._r, self.stream, self.group, self.consumer = client, stream, group, consumer

    def ensure_group(self, start_id: str = "$") -> bool:
        """Create the group (MKSTREAM); True if created, False if it existed (BUSYGROUP is not an error).

        The default "$" means a brand-new group never replays commands that sat in the stream before any
        agent existed: a plan queued hours ago must not suddenly move the arm. A restarted agent is
        unaffected, since the group's last-delivered id persists in Redis.
        """
        try:
            self._r.xgroup_create(self.stream, self.group, id=start_id, mkstream=True)
        except redis.ResponseError as exc:
            if "BUSYGROUP" in str(exc):
                return False
            raise
        log.info("created consumer group %s on %s", self.group, self.stream)
        return True

    def read_new(self, block_ms: int, count: int = 1) -> list[Entry]:
        """Entries never delivered to anyone; count=1 so a crash leaves at most one plan in flight."""
        return self._entries(
            self._r.xreadgroup(self.group, self.consumer, {self.stream: ">"}, count=count, block=block_ms)
        )

    def own_pending(self, batch: int = 100) -> Iterator[Entry]:
        """This consumer's delivered-but-unacknowledged entries (from before a crash or a lost link)."""
        last = "0"
        while True:
            got = self._entries(self._r.xreadgroup(self.group, self.consumer, {self.stream: last}, count=batch))
            if not got:
                return
            yield from got
            last = got[-1][0]

    def claim_idle(self, min_idle_ms: int, batch: int = 100) -> Iterator[Entry]:
        """Entries other (dead) consumers left pending longer than ``min_idle_ms``, now owned by us."""
        start = "0-0"
        while True:
            reply = self._r.xautoclaim(self.stream, self.group, self.consumer, min_idle_ms, start, count=batch)
            start = _id(reply[0])
            for raw_id, fields in reply[1]:
                yield _id(raw_id), dict(fields or {})
            if start == "0-0":
                return

    def ack(self, entry_id: str, pipe: Any = None) -> None:
        (pipe if pipe is not None else self._r).xack(self.stream, self.group, entry_id)

    def pending_count(self) -> int:
        return int(self._r.xpending(self.stream, self.group)["pending"])

    @staticmethod
    def _entries(reply: Any) -> list[Entry]:
        out: list[Entry] = []
        for _stream, items in reply or []:
            for raw_id, fields in items:
                # A pending entry trimmed away from the stream comes back with no fields.
                out.append((_id(raw_id), dict(fields or {})))
        return out
