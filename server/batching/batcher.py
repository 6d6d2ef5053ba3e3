"""A bounded-wait, bounded-size micro-batcher with one worker thread.

Requests are queued with a *key*; only requests with equal keys can share a batch (a hidden-state
pass at the same layers, a generation with the same token budget). The worker takes the oldest
request, waits at most ``max_wait_s`` for more with its key, runs them as one batch, and hands each
caller its own result (or the batch's exception). One worker also means the model is never driven
by two threads at once, which on a 2-core CPU only makes both slower.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from collections.abc import Callable, Hashable, Sequence
from concurrent.futures import Future
from dataclasses import dataclass, field
from typing import Any, Generic, TypeVar

T = TypeVar("T")
R = TypeVar("R")
log = logging.getLogger(__name__)

BatchFn = Callable[[Hashable, Sequence[Any]], Sequence[Any]]
#: Called after every batch with (key, batch size, seconds the batch took, queue depth left).
BatchObserver = Callable[[Hashable, int, float, int], None]


class BatcherFullError(RuntimeError):
    """The queue is at its bound: the caller should shed load (HTTP 503), not wait without limit."""


class BatcherClosedError(RuntimeError):
    """The batcher was closed; nothing more is run."""


@dataclass
class _Pending(Generic[T]):
    key: Hashable
    item: T
    alone: bool = False
    future: Future = field(default_factory=Future)
    queued_at: float = field(default_factory=time.perf_counter)


class MicroBatcher:
    def __init__(self, run_batch: BatchFn, *, max_batch: int, max_wait_s: float, max_queue: int,
                 name: str = "model", observer: BatchObserver | None = None) -> None:
        if max_batch < 1 or max_queue < 1 or max_wait_s < 0:
            raise ValueError("max_batch and max_queue must be >= 1 and max_wait_s >= 0")
        self._run_batch = run_batch
        self.max_batch, self.max_wait_s, self.max_queue = max_batch, max_wait_s, max_queue
        self.name = name
        self._observer = observer
        self._queue: deque[_Pending] = deque()
        self._cv = threading.Condition()
        self._closed = False
        self._worker_ident: int | None = None
        self._thread = threading.Thread(target=self._work, name=f"batcher-{name}", daemon=True)
        self._thread.start()

    # ------------------------------------------------------------------ callers
    def submit(self, key: Hashable, item: Any, *, alone: bool = False) -> Future:
        """Queue one item; the future resolves to its own result. ``alone`` items never share a batch
        and never wait for company."""
        pending = _Pending(key, item, alone)
        with self._cv:
            if self._closed:
                raise BatcherClosedError(f"batcher {self.name!r} is closed")
            if len(self._queue) >= self.max_queue:
                raise BatcherFullError(f"the {self.name} queue holds {len(self._queue)} requests (limit "
                                       f"{self.max_queue}); try again shortly")
            self._queue.append(pending)
            self._cv.notify()
        return pending.future

    def call(self, key: Hashable, item: Any, *, alone: bool = False) -> Any:
        """Submit and wait: the blocking form for code already running in a worker thread.

        Called from the batch function itself (a nested model call), it runs inline, since waiting on
        its own worker would deadlock.
        """
        if threading.get_ident() == self._worker_ident:
            return self._run_batch(key, [item])[0]
        return self.submit(key, item, alone=alone).result()

    @property
    def depth(self) -> int:
        with self._cv:
            return len(self._queue)

    def close(self) -> None:
        with self._cv:
            self._closed = True
            self._cv.notify_all()
        self._thread.join(timeout=30)
        while self._queue:  # never leave a caller waiting forever
            self._queue.popleft().future.set_exception(BatcherClosedError(f"batcher {self.name!r} closed"))

    # ------------------------------------------------------------------ the worker
    def _take_batch(self) -> list[_Pending] | None:
        with self._cv:
            while not self._queue and not self._closed:
                self._cv.wait()
            if self._closed:
                return None
            first = self._queue.popleft()
            batch = [first]
            if first.alone:
                return batch
            deadline = first.queued_at + self.max_wait_s
            while len(batch) < self.max_batch:
                same = [p for p in self._queue if p.key == first.key and not p.alone][: self.max_batch - len(batch)]
                for p in same:
                    self._queue.remove(p)
                batch.extend(same)
                left = deadline - time.perf_counter()
                if len(batch) >= self.max_batch or left <= 0:
                    break
                self._cv.wait(timeout=left)
                if self._closed:
                    break
            return batch

    def _run_alone(self, key: Hashable, batch: list[Any]) -> None:
        """After a batch failed: each item on its own, so the item that broke it fails only its own caller
        (a text the tokenizer refuses had failed every request batched with it). Rare, so the retry's
        cost does not matter."""
        for p in batch:
            try:
                results = self._run_batch(key, [p.item])
                if len(results) != 1:
                    raise RuntimeError(f"batch function returned {len(results)} results for 1 item")
            except BaseException as exc:  # noqa: BLE001 - the caller must hear of it
                p.future.set_exception(exc)
            else:
                p.future.set_result(results[0])

    def _work(self) -> None:
        self._worker_ident = threading.get_ident()
        while (batch := self._take_batch()) is not None:
            key = batch[0].key
            t0 = time.perf_counter()
            try:
                results = self._run_batch(key, [p.item for p in batch])
                if len(results) != len(batch):
                    raise RuntimeError(f"batch function returned {len(results)} results for {len(batch)} items")
            except Exception as exc:  # noqa: BLE001 - one bad item must not fail the others of its batch
                if len(batch) == 1:
                    batch[0].future.set_exception(exc)
                else:
                    self._run_alone(key, batch)
            except BaseException as exc:  # noqa: BLE001 - every caller must hear of it
                for p in batch:
                    p.future.set_exception(exc)
            else:
                for p, r in zip(batch, results, strict=True):
                    p.future.set_result(r)
            if self._observer is not None:
                try:
                    self._observer(key, len(batch), time.perf_counter() - t0, self.depth)
                except Exception:
                    log.exception("batch observer failed")
