"""Fixtures shared by every test package: a real Redis, isolated stream names, the public data folder."""

from __future__ import annotations

import os
from collections.abc import Iterator
from pathlib import Path
from uuid import uuid4

import pytest
import redis

from shared import ApiGraph, StreamNames, load_shipped_graph
from tests.redis_keys import delete_prefix

REPO_ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="session")
def redis_url() -> str:
    return os.environ.get("USPILOT_TEST_REDIS_URL", "redis://127.0.0.1:6379/0")


@pytest.fixture
def redis_client(redis_url: str) -> Iterator[redis.Redis]:
    """A client to the real Redis; a missing server fails the test, because skipping would hide it."""
    client = redis.Redis.from_url(redis_url, socket_connect_timeout=2, socket_timeout=5)
    try:
        client.ping()
    except redis.RedisError as exc:
        client.close()
        pytest.fail(
            f"Redis at {redis_url} does not answer ping ({exc}); start it (e.g. `redis-server`) or set "
            "USPILOT_TEST_REDIS_URL",
            pytrace=False,
        )
    yield client
    client.close()


@pytest.fixture
def stream_names(redis_client: redis.Redis) -> Iterator[StreamNames]:
    """Stream names under a prefix unique to this test, and every key under it deleted afterwards."""
    names = StreamNames.for_robot("test-robot", prefix=f"uspilot-test-{uuid4().hex[:8]}")
    yield names
    delete_prefix(redis_client, names.prefix)


@pytest.fixture(scope="session")
def ultrasound_graph() -> ApiGraph:
    return load_shipped_graph("ultrasound")


@pytest.fixture(scope="session")
def shared_data_dir() -> Path:
    """``../shared/data`` (or $USPILOT_SHARED_DATA): skipped where absent, but a failure in CI."""
    path = Path(os.environ.get("USPILOT_SHARED_DATA", REPO_ROOT.parent / "shared" / "data"))
    if not path.is_dir():
        message = f"public data folder {path} is absent (set USPILOT_SHARED_DATA)"
        if os.environ.get("CI"):
            pytest.fail(message, pytrace=False)
        pytest.skip(message)
    return path
