"""The agent's side of the two-way watchdog: is the server still there while the probe touches skin?

The server XADDs a heartbeat per robot every second (``StreamNames.server_heartbeat``). During skin
contact the guard asks :meth:`ServerWatch.stale_reason` each cycle; at most every
``check_interval_s`` that costs one pipelined round trip (XREVRANGE + TIME). The age is taken on
Redis's own clock (the entry id's milliseconds against TIME), so the server's and the robot PC's clocks
never enter it. A stale server makes the guard ABORT: the plan ends and the probe is lifted off.

The watch arms on the first beat it sees, so an agent run without any server (a bench, a lab test)
is not stopped for a server it never had; ``required`` arms it from the start (production).
A Redis failure is not the server's silence: the guard's lost-link path handles it.
"""

from __future__ import annotations

import time
from collections.abc import Callable

import redis


class ServerWatch:
    def __init__(self, client: redis.Redis, *, stream: str, timeout_s: float, required: bool = False,
                 check_interval_s: float = 0.1, clock: Callable[[], float] = time.monotonic) -> None:
        self._r, self.stream, self.timeout_s = client, stream, timeout_s
        self.armed = required
        self._interval, self._clock = check_interval_s, clock
        self._last_check = float("-inf")
        self._reason: str | None = None
        self.age_s: float | None = None

    def stale_reason(self) -> str | None:
        """Why the server counts as gone (a sentence for the step event), or None while it beats."""
        now = self._clock()
        if now - self._last_check < self._interval:
            return self._reason
        self._last_check = now
        try:
            pipe = self._r.pipeline(transaction=False)
            pipe.xrevrange(self.stream, count=1)
            pipe.time()
            newest, (seconds, micros) = pipe.execute()
        except redis.RedisError:
            return self._reason
        if newest:
            self.armed = True
            raw_id = newest[0][0]
            beat_ms = int((raw_id.decode() if isinstance(raw_id, bytes) else raw_id).split("-")[0])
            self.age_s = max(0.0, (int(seconds) * 1000 + int(micros) // 1000 - beat_ms) / 1000)
        else:
            self.age_s = None
        if not self.armed:
            self._reason = None
        elif self.age_s is None:
            self._reason = "no server heartbeat yet (the agent requires one before skin contact)"
        elif self.age_s > self.timeout_s:
            self._reason = f"server heartbeat missing for {self.age_s:.1f} s (limit {self.timeout_s:g} s)"
        else:
            self._reason = None
        return self._reason
