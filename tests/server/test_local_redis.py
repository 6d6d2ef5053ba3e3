"""The demo's Redis start-up: a real redis-server on a free loopback port, then shut down."""

from __future__ import annotations

import shutil
import socket

import pytest
import redis

from server.local_redis import ensure_local_redis, redis_answers


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.redis
def test_starts_a_loopback_redis_when_none_answers() -> None:
    if shutil.which("redis-server") is None:
        pytest.fail("redis-server is not installed (apt-get install redis-server)")
    url = f"redis://127.0.0.1:{_free_port()}/0"
    assert not redis_answers(url, timeout_s=0.2)
    try:
        assert ensure_local_redis(url).startswith("started redis-server")
        assert redis_answers(url)
        assert ensure_local_redis(url).startswith("using the Redis")
    finally:
        try:
            redis.Redis.from_url(url).shutdown(nosave=True)
        except redis.ConnectionError:
            pass  # shutdown closes the connection it came on
    assert not redis_answers(url, timeout_s=0.2)


def test_refuses_to_start_a_remote_redis() -> None:
    with pytest.raises(RuntimeError, match="loopback"):
        ensure_local_redis("redis://redis.invalid:6379/0", wait_s=0.1)
