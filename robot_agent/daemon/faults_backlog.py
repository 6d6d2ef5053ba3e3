"""The ``slow_consumer`` fault: readers of the agent's telemetry and frames fall far behind while it works.

Why this shape. The agent never waits for a reader: telemetry and frames are plain streams (no consumer
group, nothing acknowledged), XADDed with ``MAXLEN ~`` (robot_agent/daemon/publisher.py), and the server
follows them with XREAD from a cursor (server/execution/link.py ``RobotLink.follow``: a viewer's SSE
stream starting at ``0-0``; ``RobotLink.state`` XRANGEs the whole events stream). So a slow consumer
cannot block the producer; what it *can* do is (a) fall behind until trimming passes its cursor, (b) load
the one Redis the agent's control loop polls every cycle (big XRANGE replies of a stream full of frames
are the heaviest thing a reader can ask for), and (c) hold Redis memory if trimming did not work. The
fault therefore runs, against a real agent process working a plan:

* a **lagging viewer** (XREAD on telemetry and frames from where the plan starts, a small COUNT, a long
  sleep between reads: it can never catch up and trimming overtakes it), and
* a **re-scanning reader** (XRANGE of the whole frames and events streams in a tight loop: a consumer
  that keeps re-reading its backlog),

with the agent publishing far more than usual (a telemetry batch per cycle, a 32 KiB frame every other
cycle) into small MAXLENs, so the backlog builds within a plan. Measured: the streams' lengths (sampled
every 20 ms) against MAXLEN plus Redis's trimming slack, the agent's per-cycle work (the guard's control
poll and telemetry flush plus the frame XADD, timed by the runner) and its heartbeat gaps, each with and
without the readers, and the plan sent under load: it must complete with every step run once.
"""

from __future__ import annotations

import itertools
import random
import statistics
import threading
import time
from collections.abc import Callable
from typing import Any

import redis

from robot_agent.daemon.faults import (
    CHAIN,
    Bench,
    Tally,
    check_plan,
    command_fields,
    make_plan,
)

#: Small MAXLENs so that one plan's output is many times the stream's bound.
BACKLOG_MAXLEN = {"telemetry": 100, "frames": 20}
#: Runner cycles per step here (~0.24 s a step): a plan then XADDs ~300 telemetry batches and ~150 frames.
BACKLOG_CYCLES = 60
FRAME_BYTES = 32 * 1024
FRAME_EVERY = 2  # cycles; at 4 ms a cycle, ~125 frames/s
#: How often the bench samples the streams' lengths.
SAMPLE_S = 0.02


def backlog_bench_kwargs() -> dict[str, Any]:
    """Bench fields for this fault: a flood of telemetry and frames into small MAXLENs, cycles timed."""
    from robot_agent.daemon.config import StreamLimits

    limits = StreamLimits(telemetry=BACKLOG_MAXLEN["telemetry"], frames=BACKLOG_MAXLEN["frames"])
    return {
        "cycles": BACKLOG_CYCLES,
        "config_overrides": {"maxlen": limits, "telemetry_flush_s": 0.001, "frame_min_interval_s": 0.0},
        "runner_env": {"USPILOT_FAULTS_TIMING": "1", "USPILOT_FAULTS_FRAME_BYTES": str(FRAME_BYTES),
                       "USPILOT_FAULTS_FRAME_EVERY": str(FRAME_EVERY)},
    }


def trim_slack(client: redis.Redis) -> int:
    """Entries ``MAXLEN ~`` may leave above the bound: one radix-tree node (``stream-node-max-entries``)."""
    try:
        return int(client.config_get("stream-node-max-entries").get("stream-node-max-entries", 100))
    except (redis.RedisError, ValueError):
        return 100


def entries_added(client: redis.Redis, stream: str) -> int:
    """XINFO STREAM's ``entries-added`` (Redis >= 7): every entry ever XADDed, trimmed or not."""
    try:
        return int(client.xinfo_stream(stream)["entries-added"])
    except (redis.ResponseError, KeyError):
        return 0


class _Loop(threading.Thread):
    """A bench-side reader thread; :meth:`halt` stops it and joins."""

    def __init__(self, name: str) -> None:
        super().__init__(name=name, daemon=True)
        self._halt = threading.Event()
        self.errors = 0

    def halt(self) -> None:
        self._halt.set()
        self.join(timeout=10)


class LaggingViewer(_Loop):
    """XREAD from ``0-0`` with a small COUNT and a long sleep: a viewer that never keeps up."""

    def __init__(self, url: str, streams: list[str], count: int, delay_s: float) -> None:
        super().__init__("lagging-viewer")
        self.r = redis.Redis.from_url(url, socket_timeout=10)
        self.streams = streams
        self.cursors = {s: _newest_id(self.r, s) for s in streams}  # from the next entry on
        self.added0 = sum(entries_added(self.r, s) for s in streams)
        self.count, self.delay_s = count, delay_s
        self.read = 0
        self.max_lag = 0  # entries published but not (yet) read by the viewer, at the worst moment

    def _read_once(self, count: int) -> int:
        got = 0
        for stream, entries in self.r.xread(self.cursors, count=count) or []:
            key = stream.decode() if isinstance(stream, bytes) else stream
            for entry_id, _fields in entries:
                self.cursors[key] = entry_id.decode() if isinstance(entry_id, bytes) else entry_id
                got += 1
        self.read += got
        return got

    def run(self) -> None:
        while not self._halt.is_set():
            try:
                self._read_once(self.count)
                behind = sum(entries_added(self.r, s) for s in self.streams) - self.added0 - self.read
                self.max_lag = max(self.max_lag, behind)
            except redis.RedisError:
                self.errors += 1
            self._halt.wait(self.delay_s)

    def drain(self) -> None:
        """Read whatever is left after the cursor (what trimming has not taken)."""
        while self._read_once(1000):
            pass
        self.r.close()


class Rescanner(_Loop):
    """XRANGE of the whole frames and events streams, again and again: the heaviest reads there are."""

    def __init__(self, url: str, streams: list[str]) -> None:
        super().__init__("rescanner")
        self.r = redis.Redis.from_url(url, socket_timeout=10)
        self.streams = streams
        self.scans = 0
        self.bytes = 0

    def run(self) -> None:
        while not self._halt.is_set():
            try:
                for s in self.streams:
                    entries = self.r.xrange(s)
                    self.bytes += sum(len(v) for _i, f in entries for v in f.values())
                self.scans += 1
            except redis.RedisError:
                self.errors += 1
        self.r.close()


class LengthSampler(_Loop):
    """XLEN of each stream every :data:`SAMPLE_S`; keeps the largest seen."""

    def __init__(self, url: str, streams: list[str]) -> None:
        super().__init__("length-sampler")
        self.r = redis.Redis.from_url(url, socket_timeout=10)
        self.streams = streams
        self.max_len = dict.fromkeys(streams, 0)

    def run(self) -> None:
        while not self._halt.is_set():
            try:
                pipe = self.r.pipeline(transaction=False)
                for s in self.streams:
                    pipe.xlen(s)
                for s, n in zip(self.streams, pipe.execute(), strict=True):
                    self.max_len[s] = max(self.max_len[s], int(n))
            except redis.RedisError:
                self.errors += 1
            self._halt.wait(SAMPLE_S)
        self.r.close()


def cycle_work_us(log: list[str], key: str) -> list[int]:
    """Every cycle's work (µs) the runner timed for plan ``key`` (its ``timing`` lines)."""
    out: list[int] = []
    for line in log:
        if line.startswith(f"timing {key}:"):
            out += [int(v) for v in line.split()[2].split(",") if v]
    return out


def heartbeat_gaps_ms(client: redis.Redis, stream: str, t0: float, t1: float) -> list[float]:
    """Gaps between consecutive heartbeat entries (their ids' milliseconds) between wall times t0 and t1."""
    entries = client.xrange(stream, f"{int(t0 * 1000)}", f"{int(t1 * 1000) + 1}")
    ms = [int((i.decode() if isinstance(i, bytes) else i).split("-")[0]) for i, _f in entries]
    return [float(b - a) for a, b in itertools.pairwise(ms)]


def timing_summary(us: list[int]) -> dict[str, float] | None:
    """p50 / p99 / max of cycle work in milliseconds."""
    if not us:
        return None
    ordered = sorted(us)
    p99 = ordered[min(len(ordered) - 1, int(0.99 * len(ordered)))]
    return {"p50": round(statistics.median(ordered) / 1000, 3), "p99": round(p99 / 1000, 3),
            "max": round(ordered[-1] / 1000, 3), "n": len(ordered)}


def gap_summary(gaps: list[float]) -> dict[str, float] | None:
    if not gaps:
        return None
    return {"p50": round(statistics.median(gaps), 1), "max": round(max(gaps), 1), "n": len(gaps)}


def _plan_window(bench: Bench, key: str) -> tuple[dict | None, float, float]:
    t0 = time.time()
    bench.send(command_fields(make_plan(), key))
    outcome = bench.wait_outcomes([key])[key]
    return outcome, t0, time.time()


#: The three conditions each run goes through, in order: no reader, a lagging viewer, and the viewer
#: with a re-scanning reader beside it.
CONDITIONS = ("no_reader", "lagging_viewer", "viewer_and_rescanner")


def fault_slow_consumer(bench: Bench, rng: random.Random, runs: int, progress: Callable[[str], None]) -> Tally:
    """Per run, one plan in each of :data:`CONDITIONS` (the viewer's COUNT and delay and the plan's start
    after the readers are random); every plan must complete with every step run once, the streams stay
    within MAXLEN plus the trimming slack."""
    tally = Tally()
    names = bench.names
    streams = [names.telemetry, names.frames]
    bound = {names.telemetry: BACKLOG_MAXLEN["telemetry"], names.frames: BACKLOG_MAXLEN["frames"]}
    slack = trim_slack(bench.r)
    work_us: dict[str, list[int]] = {c: [] for c in CONDITIONS}
    gaps: dict[str, list[float]] = {c: [] for c in CONDITIONS}
    max_len = dict.fromkeys(streams, 0)
    read = trimmed = max_lag = scans = 0
    scanned_bytes = 0
    bench.spawn()
    bench.wait_up()
    for run in range(runs):
        failures: list[str] = []
        outcomes: dict[str, dict | None] = {}
        notes = []
        for cond in CONDITIONS:
            key = f"slow{run}-{cond}"
            threads: list[_Loop] = []
            viewer = None
            if cond != "no_reader":
                viewer = LaggingViewer(bench.agent_url, streams, count=rng.choice((5, 10, 50)),
                                       delay_s=rng.uniform(0.1, 0.5))
                threads.append(viewer)
                if cond == "viewer_and_rescanner":
                    threads.append(Rescanner(bench.agent_url, [names.frames, names.events]))
            sampler = LengthSampler(bench.agent_url, streams)
            for thread in (sampler, *threads):
                thread.start()
            time.sleep(rng.uniform(0.0, 0.2))
            try:
                outcomes[key], t0, t1 = _plan_window(bench, key)
            finally:
                for thread in (*threads, sampler):
                    thread.halt()
            for s in streams:
                max_len[s] = max(max_len[s], sampler.max_len[s])
                if sampler.max_len[s] > bound[s] + slack:
                    failures.append(f"{s}: {sampler.max_len[s]} entries, over MAXLEN {bound[s]} + {slack}")
            if viewer is not None:
                viewer.drain()
                added = sum(entries_added(bench.r, s) for s in streams) - viewer.added0
                read += viewer.read
                trimmed += max(0, added - viewer.read)
                max_lag = max(max_lag, viewer.max_lag)
                notes.append(f"viewer COUNT {viewer.count}/{viewer.delay_s:.2f} s read {viewer.read} of {added}")
            for thread in threads:
                if isinstance(thread, Rescanner):
                    scans += thread.scans
                    scanned_bytes += thread.bytes
            gaps[cond] += heartbeat_gaps_ms(bench.r, names.heartbeat, t0, t1)
        log = bench.runner_log()
        for key, out in outcomes.items():
            failures += check_plan(log, key, len(CHAIN), out, "completed")
            work_us[key.split("-", 1)[1]] += cycle_work_us(log, key)
        tally.add_run(len(outcomes), sum(o is None for o in outcomes.values()), failures, run=run)
        progress(f"slow_consumer {run + 1}/{runs}: {'; '.join(notes)}; streams at most "
                 f"{[max_len[s] for s in streams]}")
    period_ms = bench.heartbeat_period_s * 1000
    tally.extra.update({
        "streams": {"telemetry": {"maxlen": BACKLOG_MAXLEN["telemetry"], "max_len_seen": max_len[names.telemetry]},
                    "frames": {"maxlen": BACKLOG_MAXLEN["frames"], "max_len_seen": max_len[names.frames]},
                    "trim_slack": slack},
        "lagging_viewer": {"entries_read": read, "entries_trimmed_before_read": trimmed,
                           "max_lag_entries": max_lag},
        "rescanner": {"full_scans": scans, "mb_read": round(scanned_bytes / 2**20, 1)},
        "control_cycle_work_ms": {c: timing_summary(work_us[c]) for c in CONDITIONS},
        "heartbeat_gap_ms": {"period_ms": period_ms, **{c: gap_summary(gaps[c]) for c in CONDITIONS},
                             "stale_gaps": sum(g > 3 * period_ms for c in CONDITIONS for g in gaps[c])},
        "note": ("the agent never waits for a reader (no consumer group on telemetry or frames): a slow one "
                 "loses what trimming passes (telemetry is lossy by design) and commands are unaffected; "
                 "control_cycle_work_ms is the guard's control poll + telemetry flush + one frame XADD per "
                 "cycle (without the runner's sleep): what Redis load can slow, since every call waits on the "
                 "one Redis the readers also use"),
    })
    return tally


def _newest_id(client: redis.Redis, stream: str) -> str:
    newest = client.xrevrange(stream, count=1)
    if not newest:
        return "0-0"
    raw = newest[0][0]
    return raw.decode() if isinstance(raw, bytes) else raw
