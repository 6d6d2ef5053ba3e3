"""The server's side of the two-way watchdog: a heartbeat per robot, so an agent in skin contact can
tell that the service that could stop it is still there (robot_agent/daemon/server_watch.py).

Every replica beats for the robots it knows (the default robot and any it sent work to); the agent
only needs one replica alive. Beats go on a stream of their own, trimmed, on Redis's clock.
"""

from __future__ import annotations

import asyncio
import logging
from collections.abc import Callable

import redis

from server.execution.link import RobotLink
from shared.streams import HeartbeatEnvelope, encode_entry

log = logging.getLogger(__name__)
#: Server beats kept per robot (the agent reads only the newest).
MAXLEN = 100


async def beat_once(link: RobotLink, robots: set[str], seq: int) -> None:
    async with link.redis.pipeline(transaction=False) as pipe:
        for robot_id in sorted(robots):
            names = link.names(robot_id)
            env = HeartbeatEnvelope(robot_id=names.robot_id, source="server", seq=seq)
            pipe.xadd(names.server_heartbeat, encode_entry(env), maxlen=MAXLEN, approximate=True)
        await pipe.execute()


async def server_heartbeats(link: RobotLink, robots: Callable[[], set[str]], period_s: float) -> None:
    """Beat every ``period_s`` until cancelled; a Redis outage is logged and waited out."""
    seq = 0
    while True:
        try:
            await beat_once(link, robots(), seq)
            seq += 1
        except redis.RedisError as exc:
            log.warning("server heartbeat not sent: %s", exc)
        await asyncio.sleep(period_s)
