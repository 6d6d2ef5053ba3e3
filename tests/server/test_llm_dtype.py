"""The model's dtype: "auto" takes bf16 only where the hardware runs it natively."""

from __future__ import annotations

import pytest
import torch

from server.llm.base import LLMBackend
from server.llm.hf_causal import native_bf16, resolve_dtype
from server.settings import Settings


def test_auto_follows_the_hardware_and_named_dtypes_pass_through() -> None:
    cpu = torch.device("cpu")
    assert resolve_dtype("auto", cpu) == ("bfloat16" if native_bf16(cpu) else "float32")
    assert resolve_dtype("auto", torch.device("cuda")) == "bfloat16"
    assert resolve_dtype("float32", cpu) == "float32" and resolve_dtype("bfloat16", cpu) == "bfloat16"
    with pytest.raises(ValueError, match="not one of auto"):
        resolve_dtype("int8", cpu)


def test_the_backend_runs_in_the_resolved_dtype(llm: LLMBackend, settings: Settings) -> None:
    """The configured dtype ("auto" unless USPILOT_LLM__DTYPE says otherwise) is the one the weights hold."""
    want = getattr(torch, resolve_dtype(settings.llm.dtype, torch.device("cpu")))
    assert llm.dtype == want
    assert next(llm.model.parameters()).dtype == want
