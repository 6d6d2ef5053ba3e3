"""Cleaning up a test's own Redis namespace: every test (and test module) works under a unique key
prefix on the shared real Redis and deletes it afterwards, so runs never clobber each other."""

from __future__ import annotations

import redis


def delete_prefix(client: redis.Redis, prefix: str) -> None:
    """Delete every key under ``prefix:``."""
    keys = list(client.scan_iter(match=f"{prefix}:*", count=500))
    if keys:
        client.delete(*keys)


def delete_prefix_at(redis_url: str, prefix: str) -> None:
    """:func:`delete_prefix` through a client of its own (for fixtures that hold none)."""
    client = redis.Redis.from_url(redis_url)
    try:
        delete_prefix(client, prefix)
    finally:
        client.close()
