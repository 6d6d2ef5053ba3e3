"""One language-model interface that the router, the planner and QA all use, and its backends."""

from server.llm.base import (
    AdapterNotFoundError,
    BackendCapabilityError,
    HiddenStates,
    LLMBackend,
    ModelNotAvailableError,
)
from server.llm.factory import get_backend, load_backend

__all__ = [
    "AdapterNotFoundError",
    "BackendCapabilityError",
    "HiddenStates",
    "LLMBackend",
    "ModelNotAvailableError",
    "get_backend",
    "load_backend",
]
