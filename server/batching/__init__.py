"""Micro-batching: concurrent requests share the model's forward passes."""

from server.batching.batcher import BatcherFullError, MicroBatcher
from server.batching.llm import BatchedLLM

__all__ = ["BatchedLLM", "BatcherFullError", "MicroBatcher"]
