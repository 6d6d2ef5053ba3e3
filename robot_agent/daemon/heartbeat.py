"""Agent liveness: a HeartbeatEnvelope (source "agent", seq from 0 at each start) every period, from a thread.

A thread, not the main loop, so beats keep coming while a long step runs or the consumer blocks; the
server tells a busy agent from a dead one by the beats, and a restart by ``seq`` going back to 0.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable

import redis

from robot_agent.daemon.publisher import LinkState
from shared.streams import HeartbeatEnvelope, encode_entry

log = logging.getLogger(__name__)


class HeartbeatThread:
    def __init__(
        self,
        client: redis.Redis,
        *,
        robot_id: str,
        stream: str,
        maxlen: int,
        period_s: float,
        state: Callable[[], str],
        link: LinkState,
        exam_setpoint_n: float | None = None,
    ) -> None:
        self._r, self._robot_id, self._stream, self._maxlen = client, robot_id, stream, maxlen
        self._exam_setpoint_n = exam_setpoint_n
        self._period_s, self._state, self._link = period_s, state, link
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.seq = 0

    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name="agent-heartbeat", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2)

    def beat(self) -> bool:
        """Send one beat; False (and the link marked lost) when Redis does not take it."""
        env = HeartbeatEnvelope(robot_id=self._robot_id, source="agent", seq=self.seq, state=self._state(),
                                exam_setpoint_n=self._exam_setpoint_n)
        try:
            self._r.xadd(self._stream, encode_entry(env), maxlen=self._maxlen, approximate=True)
        except redis.RedisError as exc:
            self._link.mark_lost(f"heartbeat XADD failed: {exc}")
            return False
        self.seq += 1
        return True

    def _run(self) -> None:
        while not self._stop.is_set():
            self.beat()
            self._stop.wait(self._period_s)
