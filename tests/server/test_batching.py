"""The micro-batcher: each caller gets its own result, batches stay within their bounds, waits are
bounded, failures reach every caller; and with the real model, batched calls equal solo calls."""

from __future__ import annotations

import threading
import time
from concurrent.futures import ThreadPoolExecutor

import pytest
import torch

from server.batching import BatchedLLM, BatcherFullError, MicroBatcher
from server.llm import LLMBackend
from server.settings import BatchingSettings


class Recorder:
    """A batch function that squares numbers and remembers every batch it was given."""

    def __init__(self, delay_s: float = 0.0) -> None:
        self.batches: list[tuple[object, list[int]]] = []
        self.delay_s = delay_s
        self.lock = threading.Lock()

    def __call__(self, key, items):  # type: ignore[no-untyped-def]
        with self.lock:
            self.batches.append((key, list(items)))
        time.sleep(self.delay_s)
        return [key[1] * x * x for x in items]


def test_concurrent_callers_each_get_their_own_result_in_shared_batches() -> None:
    rec = Recorder(delay_s=0.01)
    batcher = MicroBatcher(rec, max_batch=8, max_wait_s=0.02, max_queue=100)
    try:
        with ThreadPoolExecutor(32) as pool:
            results = list(pool.map(lambda i: batcher.call(("sq", 1 if i % 2 else -1), i), range(64)))
        assert results == [(1 if i % 2 else -1) * i * i for i in range(64)]
        sizes = [len(items) for _k, items in rec.batches]
        assert sum(sizes) == 64 and max(sizes) <= 8 and max(sizes) > 1  # batched, and never over the bound
        for key, items in rec.batches:  # only equal keys share a batch
            assert all((1 if i % 2 else -1) == key[1] for i in items)
    finally:
        batcher.close()


def test_a_lone_request_waits_no_longer_than_the_bound() -> None:
    batcher = MicroBatcher(Recorder(), max_batch=16, max_wait_s=0.05, max_queue=10)
    try:
        t0 = time.perf_counter()
        assert batcher.call(("sq", 1), 3) == 9
        assert time.perf_counter() - t0 < 0.5
        alone = MicroBatcher(Recorder(), max_batch=16, max_wait_s=5.0, max_queue=10)
        t0 = time.perf_counter()
        assert alone.call(("sq", 1), 4, alone=True) == 16  # "alone" items never wait for company
        assert time.perf_counter() - t0 < 1.0
        alone.close()
    finally:
        batcher.close()


def test_a_failing_batch_fails_each_of_its_callers_and_the_batcher_goes_on() -> None:
    def flaky(key, items):  # type: ignore[no-untyped-def]
        if any(x < 0 for x in items):
            raise ValueError("negative input")
        return [x + 1 for x in items]

    batcher = MicroBatcher(flaky, max_batch=4, max_wait_s=0.0, max_queue=10)
    try:
        with pytest.raises(ValueError, match="negative"):
            batcher.call(("k",), -1)
        assert batcher.call(("k",), 1) == 2
    finally:
        batcher.close()


def test_one_bad_item_fails_only_its_own_caller_not_its_batch() -> None:
    """Issue 21, defect 2: a text the tokenizer refused failed every request batched with it (69 of 105)."""
    calls: list[list[int]] = []

    def picky(key, items):  # type: ignore[no-untyped-def]
        calls.append(list(items))
        time.sleep(0.01)
        if any(x < 0 for x in items):
            raise ValueError("negative input")
        return [x + 1 for x in items]

    batcher = MicroBatcher(picky, max_batch=8, max_wait_s=0.05, max_queue=100)
    try:
        def call(x: int) -> object:
            try:
                return batcher.call(("k",), x)
            except ValueError as exc:
                return exc

        with ThreadPoolExecutor(16) as pool:
            results = list(pool.map(call, [-1, *range(1, 16)]))
        assert isinstance(results[0], ValueError) and results[1:] == [x + 1 for x in range(1, 16)], results
        assert any(len(c) > 1 and -1 in c for c in calls), "the bad item was never batched with others"
    finally:
        batcher.close()


def test_a_full_queue_is_refused_not_grown() -> None:
    gate = threading.Event()

    def slow(key, items):  # type: ignore[no-untyped-def]
        gate.wait(5)
        return list(items)

    batcher = MicroBatcher(slow, max_batch=1, max_wait_s=0.0, max_queue=2)
    try:
        first = batcher.submit(("k",), 0)
        time.sleep(0.05)  # the worker holds item 0; two more fill the queue
        batcher.submit(("k",), 1)
        batcher.submit(("k",), 2)
        with pytest.raises(BatcherFullError):
            batcher.submit(("k",), 3)
        gate.set()
        assert first.result(timeout=5) == 0
    finally:
        gate.set()
        batcher.close()


@pytest.mark.model
def test_partial_forward_equals_the_full_models_hidden_states(llm: LLMBackend) -> None:
    texts = ["Scan the left kidney, please.", "What does an echogenic liver mean?"]
    enc = llm._encode(texts, "right")  # type: ignore[attr-defined]
    with torch.inference_mode():
        full = llm.model(**enc, output_hidden_states=True, use_cache=False).hidden_states  # type: ignore[attr-defined]
    mid = llm.hidden_states(texts, [20])  # runs only 20 of the 30 blocks
    assert torch.equal(mid.states[0], full[20])
    top = llm.hidden_states(texts, [-1])  # the top layer takes the full path
    assert torch.equal(top.states[0], full[30])


@pytest.mark.model
def test_batched_model_calls_equal_solo_calls_under_concurrency(llm: LLMBackend) -> None:
    sizes: list[int] = []
    batched = BatchedLLM(llm, BatchingSettings(max_batch=8, max_wait_ms=30.0),
                         observer=lambda key, n, s, d: sizes.append(n))
    texts = ["Move the probe to the left carotid artery.", "Is a 5 mm gallbladder wall thick?",
             "stop", "Take a picture of the thyroid and send it to endocrinology, then park the arm.",
             "hello there", "Check the bladder volume before the patient voids."]
    try:
        solo = [llm.embed([t], layer=20) for t in texts]
        with ThreadPoolExecutor(len(texts)) as pool:
            together = list(pool.map(lambda t: batched.embed([t], layer=20), texts))
        for s, t in zip(solo, together, strict=True):
            assert s.shape == t.shape == (1, llm.hidden_size)
            # bf16 sums in another order once rows are padded to a neighbour's length: equal to ~1e-3.
            cos = float(torch.nn.functional.cosine_similarity(s, t).item())
            assert cos > 0.999, cos
        # Each caller got its own text's vector, not a neighbour's.
        sims = torch.nn.functional.cosine_similarity(torch.cat(solo)[:, None], torch.cat(together)[None], dim=-1)
        assert torch.equal(sims.argmax(dim=1), torch.arange(len(texts)))
        assert max(sizes) > 1
        # Generation batches too, and each prompt keeps its own continuation.
        prompts = [llm.chat_prompt("Name one organ of the abdomen."), llm.chat_prompt("Say just: yes")]
        with ThreadPoolExecutor(2) as pool:
            outs = list(pool.map(lambda p: batched.generate([p], max_new_tokens=8), prompts))
        assert all(len(o) == 1 and o[0] for o in outs)
        assert outs[0] != outs[1]
    finally:
        batched.close()
