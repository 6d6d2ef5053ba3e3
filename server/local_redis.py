"""Starting a throwaway Redis on this machine for the demo when none answers.

Production points ``USPILOT_REDIS_URL`` at a managed Redis; this exists so the README's one command
works on a fresh machine. It only ever binds to loopback.
"""

from __future__ import annotations

import shutil
import subprocess
import time
from urllib.parse import urlparse

import redis


def redis_answers(url: str, timeout_s: float = 1.0) -> bool:
    try:
        return bool(redis.Redis.from_url(url, socket_connect_timeout=timeout_s, socket_timeout=timeout_s).ping())
    except redis.RedisError:
        return False


def ensure_local_redis(url: str, wait_s: float = 10.0) -> str:
    """Return a message saying which Redis is used; start ``redis-server`` on loopback if needed."""
    if redis_answers(url):
        return f"using the Redis at {url}"
    parsed = urlparse(url)
    host, port = parsed.hostname or "127.0.0.1", parsed.port or 6379
    if host not in ("127.0.0.1", "localhost", "::1"):
        raise RuntimeError(f"no Redis answers at {url}, and only a loopback one can be started here")
    server = shutil.which("redis-server")
    if server is None:
        raise RuntimeError("no Redis answers and redis-server is not installed: apt-get install redis-server")
    subprocess.run([server, "--daemonize", "yes", "--bind", "127.0.0.1", "--port", str(port), "--save", "",
                    "--appendonly", "no"], check=True, capture_output=True)
    deadline = time.monotonic() + wait_s
    while time.monotonic() < deadline:
        if redis_answers(url):
            return f"started redis-server on 127.0.0.1:{port}"
        time.sleep(0.1)
    raise RuntimeError(f"redis-server was started but {url} did not answer within {wait_s:.0f} s")
