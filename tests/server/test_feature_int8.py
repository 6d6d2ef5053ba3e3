"""The router's feature forward on int8 copies of the lower blocks (``llm.feature_quantization``)."""

from __future__ import annotations

import pytest
import torch

from server.llm.base import LLMBackend
from server.llm.hf_causal import HFCausalLM, resolve_feature_quantization
from server.router.hidden_state import HiddenStateRouter
from server.services import Services

CPU, GPU = torch.device("cpu"), torch.device("cuda")
TEXTS = ["Scan the left kidney, please.", "What does an echogenic liver mean?", "stop",
         "Take a picture of the thyroid and send it to endocrinology, then park the arm."]


def test_auto_quantizes_on_any_cpu_and_int8_refuses_a_gpu() -> None:
    assert resolve_feature_quantization("auto", torch.float32, CPU) is True
    assert resolve_feature_quantization("auto", torch.bfloat16, CPU) is True  # the same features on every CPU
    assert resolve_feature_quantization("auto", torch.float32, GPU) is False
    assert resolve_feature_quantization("none", torch.float32, CPU) is False
    assert resolve_feature_quantization("int8", torch.bfloat16, CPU) is True
    with pytest.raises(ValueError, match="CPU"):
        resolve_feature_quantization("int8", torch.bfloat16, GPU)
    with pytest.raises(ValueError, match="not one of"):
        resolve_feature_quantization("int4", torch.float32, CPU)


@pytest.fixture(scope="module")
def int8_llm(llm: LLMBackend) -> HFCausalLM:
    """The embedded model in float32 without adapters, its feature forward on int8 copies."""
    assert isinstance(llm, HFCausalLM)
    model = llm.model if llm.dtype == torch.float32 else llm.fresh_model(torch.float32)
    twin = llm.with_model(model)
    twin.dtype, twin.feature_int8 = torch.float32, True
    return twin


@pytest.mark.model
def test_int8_features_stay_close_to_float_and_do_not_depend_on_the_batch(int8_llm: HFCausalLM) -> None:
    with torch.inference_mode():
        enc = int8_llm._encode(TEXTS, "right")
        exact = int8_llm._states_below_top(enc, int8_llm.model.model.layers[:6])[6]  # the float32 blocks themselves
    float_pooled = (exact * enc["attention_mask"][..., None]).sum(1) / enc["attention_mask"].sum(1, keepdim=True)
    batched = int8_llm.hidden_states(TEXTS, [6]).pooled("mean")[0]
    assert len(int8_llm._int8_blocks) == 6  # the copies exist, and only the six blocks the layer needs
    solo = torch.cat([int8_llm.hidden_states([t], [6]).pooled("mean")[0] for t in TEXTS])
    # One text alone or beside others of other lengths: the same vector (each row is quantised alone).
    assert torch.equal(batched, solo)
    cos = torch.nn.functional.cosine_similarity(batched, float_pooled, dim=-1)
    assert bool((cos > 0.98).all()), cos
    assert not torch.equal(batched, float_pooled)  # the int8 path did run
    # Each text keeps its own vector, not a neighbour's.
    sims = torch.nn.functional.cosine_similarity(batched[:, None], float_pooled[None], dim=-1)
    assert torch.equal(sims.argmax(dim=1), torch.arange(len(TEXTS)))


@pytest.mark.model
def test_layers_at_or_above_the_adapters_take_the_models_own_blocks(llm: LLMBackend) -> None:
    """A copy would not carry the adapters' hooks, so a layer past the first adapted one is never quantised."""
    assert isinstance(llm, HFCausalLM) and llm.adapter_bank is not None
    first = llm.adapter_bank.first_layer
    before = len(llm._int8_blocks)
    enc = llm._encode(TEXTS[:2], "right")
    with torch.inference_mode():
        full = llm.model(**enc, output_hidden_states=True, use_cache=False).hidden_states
    above = llm.hidden_states(TEXTS[:2], [first + 1])
    assert torch.equal(above.states[0], full[first + 1])
    assert len(llm._int8_blocks) == before


@pytest.mark.model
def test_start_up_makes_the_copies_the_router_reads(services: Services) -> None:
    """The copies are made while the services are built, not inside the first /route."""
    llm = services.llm
    assert isinstance(services.router, HiddenStateRouter)
    if llm.feature_int8:  # type: ignore[attr-defined]
        assert len(llm._int8_blocks) >= services.router.checkpoint.layer  # type: ignore[attr-defined]
    else:
        assert llm._int8_blocks == []  # type: ignore[attr-defined]
