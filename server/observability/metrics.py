"""Prometheus metrics, one registry per app (so two apps in one process, as in tests, never collide).

Latency buckets span a 5 ms route to a minute-long generation; batch-size buckets are the powers of
two a micro-batcher can fill.
"""

from __future__ import annotations

from collections.abc import Hashable, Mapping

from prometheus_client import CONTENT_TYPE_LATEST, CollectorRegistry, Counter, Gauge, Histogram, generate_latest

LATENCY_BUCKETS_S = (0.005, 0.01, 0.02, 0.03, 0.05, 0.075, 0.1, 0.2, 0.3, 0.5, 0.75, 1.0, 1.5, 2.5, 5.0, 10.0,
                     20.0, 40.0, 60.0)
BATCH_BUCKETS = (1, 2, 4, 8, 16, 32, 64, 128, 256)


class Metrics:
    content_type = CONTENT_TYPE_LATEST

    def __init__(self) -> None:
        self.registry = CollectorRegistry()
        r = self.registry
        self.requests = Counter("uspilot_requests", "HTTP requests by endpoint and status", ["endpoint", "status"],
                                registry=r)
        self.request_seconds = Histogram("uspilot_request_seconds", "HTTP request latency by endpoint",
                                         ["endpoint"], buckets=LATENCY_BUCKETS_S, registry=r)
        self.stage_seconds = Histogram("uspilot_stage_seconds", "Time per pipeline stage (route, decompose, "
                                       "select, order, validate, publish, agent_ack)", ["endpoint", "stage"],
                                       buckets=LATENCY_BUCKETS_S, registry=r)
        self.batch_size = Histogram("uspilot_batch_size", "Requests per model forward", ["operation"],
                                    buckets=BATCH_BUCKETS, registry=r)
        self.batch_seconds = Histogram("uspilot_batch_seconds", "Model time per batch", ["operation"],
                                       buckets=LATENCY_BUCKETS_S, registry=r)
        self.queue_depth = Gauge("uspilot_batch_queue_depth", "Model calls waiting for the batcher", registry=r)
        self.heartbeat_age = Gauge("uspilot_robot_heartbeat_age_seconds", "Seconds since a robot's last heartbeat "
                                   "(-1: never seen)", ["robot_id"], registry=r)
        self.auth_refusals = Counter("uspilot_auth_refusals", "Requests refused by authentication", ["status"],
                                     registry=r)

    def observe_stages(self, endpoint: str, timings_ms: Mapping[str, float]) -> None:
        for stage, ms in timings_ms.items():
            if isinstance(ms, int | float) and ms >= 0:
                self.stage_seconds.labels(endpoint=endpoint, stage=stage).observe(ms / 1e3)

    def observe_batch(self, key: Hashable, size: int, seconds: float, depth: int) -> None:
        """The micro-batcher's observer: ``key[0]`` names the operation (hidden, generate, pairs, solo)."""
        op = str(key[0]) if isinstance(key, tuple) and key else str(key)
        self.batch_size.labels(operation=op).observe(size)
        self.batch_seconds.labels(operation=op).observe(seconds)
        self.queue_depth.set(depth)

    def render(self) -> bytes:
        return generate_latest(self.registry)
