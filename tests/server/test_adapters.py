"""LLaMA-Adapter knowledge adapters on the real embedded model: zero-gate identity, grouped-query
attention, save/load, a mixed batch in one forward, no leaking between requests, unknown names."""

from __future__ import annotations

import copy
import threading
from collections.abc import Iterator
from pathlib import Path

import pytest
import torch
from fastapi.testclient import TestClient

from server.llm.adapters import AdapterCheckpoint, KnowledgeAdapter, shipped_adapters
from server.llm.base import AdapterNotFoundError
from server.llm.hf_causal import HFCausalLM
from server.planner.subtasks import adapter_prompt, decomposition_prompt

TEXTS = ["What is a thyroid nodule?", "Scan the liver and send the report to hepatology."]
#: bf16 logits of a row differ by batch shape (other kernels' blocking): base rows here by up to 0.75.
BATCH_TOL = 1.0

pytestmark = pytest.mark.model


def _adapter(llm: HFCausalLM, name: str, seed: int, gate: float) -> KnowledgeAdapter:
    bank_layers = llm.adapter_bank.n_layers if llm.adapter_bank is not None else 24
    a = KnowledgeAdapter(name, n_layers=bank_layers, adapter_len=10, hidden_size=llm.hidden_size,
                         n_heads=int(llm.model.config.num_attention_heads), seed=seed)
    with torch.no_grad():
        a.gate.fill_(gate)
    return a


@pytest.fixture(scope="module")
def hf(llm) -> HFCausalLM:  # type: ignore[no-untyped-def]
    assert isinstance(llm, HFCausalLM)
    return llm


@pytest.fixture(scope="module")
def test_adapters(hf: HFCausalLM) -> Iterator[tuple[str, str, str]]:
    """Three adapters of the tests' own (zero gate, and two with different prompts and gates), removed after."""
    names = ("t_zero", "t_a", "t_b")
    hf.attach_adapter(_adapter(hf, names[0], seed=1, gate=0.0))
    # Gates of a trained adapter's size: random prompts behind gates of 0.5 push the logits ~40 away and
    # make the model chaotic, so bf16 noise from another batch shape would grow past any tolerance.
    hf.attach_adapter(_adapter(hf, names[1], seed=2, gate=0.05))
    hf.attach_adapter(_adapter(hf, names[2], seed=3, gate=-0.05))
    yield names
    for n in names:
        hf.adapter_bank.remove(n)  # type: ignore[union-attr]


def test_zero_gate_is_exactly_the_base_model(hf: HFCausalLM, test_adapters: tuple[str, str, str]) -> None:
    zero, a, _ = test_adapters
    base = hf.logits(TEXTS)
    assert torch.equal(hf.logits(TEXTS, zero), base)
    assert torch.equal(hf.logits(TEXTS, [zero, None]), base)
    # The same prompts with an open gate do change the model: the equality above is not vacuous.
    assert not torch.allclose(hf.logits(TEXTS, a), base, atol=0.5)
    prompt = hf.chat_prompt("What is a thyroid nodule?")
    assert hf.generate([prompt], max_new_tokens=12, adapter=zero) == hf.generate([prompt], max_new_tokens=12)


def test_grouped_query_attention_shapes(hf: HFCausalLM, test_adapters: tuple[str, str, str]) -> None:
    bank = hf.adapter_bank
    assert bank is not None
    assert (bank.n_heads, bank.n_kv_heads, bank.head_dim) == (9, 3, 64)  # SmolLM2: 9 query, 3 KV heads
    assert bank.first_layer == hf.num_layers - bank.n_layers == 6  # the router's layer n-L
    attn = hf.model.model.layers[bank.first_layer].self_attn
    adapter = bank.adapters[test_adapters[1]]
    assert attn.k_proj(adapter.prompt[0].to(hf.dtype)).shape == (10, 3 * 64)
    logits = hf.logits(TEXTS, test_adapters[1])
    assert logits.shape == hf.logits(TEXTS).shape and torch.isfinite(logits).all()


def test_matches_peft_adaption_prompt(hf: HFCausalLM, test_adapters: tuple[str, str, str]) -> None:
    """Our per-row module computes what peft's AdaptionPrompt computes for one adapter (same prompts,
    the gate equal on every head): the formulation is the paper's, only the selection differs."""
    from peft import AdaptionPromptConfig, get_peft_model

    ours = hf.adapter_bank.adapters[test_adapters[1]]  # type: ignore[union-attr]
    reference = get_peft_model(copy.deepcopy(hf.model),
                               AdaptionPromptConfig(adapter_len=10, adapter_layers=ours.n_layers, task_type="CAUSAL_LM"))
    first = hf.num_layers - ours.n_layers
    with torch.no_grad():
        for k in range(ours.n_layers):
            module = reference.base_model.model.model.layers[first + k].self_attn
            module.adaption_prompt.copy_(ours.prompt[k].to(module.adaption_prompt.dtype)[None])
            module.adaption_gate.fill_(float(ours.gate[k, 0]))
        enc = hf._encode(TEXTS[:1], "right")
        expected = reference(**enc, use_cache=False).logits
    got = hf.logits(TEXTS[:1], test_adapters[1])
    assert (got.float() - expected.float()).abs().max() < 0.25
    assert torch.equal(got.argmax(-1), expected.argmax(-1))


def test_save_load_round_trip_is_identical(hf: HFCausalLM, test_adapters: tuple[str, str, str],
                                           tmp_path: Path) -> None:
    original = hf.adapter_bank.adapters[test_adapters[2]]  # type: ignore[union-attr]
    ckpt = AdapterCheckpoint.of(original, hf.name, {"note": "test"})
    ckpt.name = "t_loaded"
    path = tmp_path / "t_loaded.pt"
    ckpt.save(path)
    hf.load_adapters([path])
    try:
        assert AdapterCheckpoint.load(path).metrics == {"note": "test"}
        assert torch.equal(hf.logits(TEXTS, "t_loaded"), hf.logits(TEXTS, test_adapters[2]))
    finally:
        hf.adapter_bank.remove("t_loaded")  # type: ignore[union-attr]
    other = AdapterCheckpoint.of(original, "hf:some-other-model")
    other.save(path)
    with pytest.raises(ValueError, match="trained on"):
        hf.load_adapters([path])


def test_mixed_batch_in_one_forward_equals_each_alone(hf: HFCausalLM, test_adapters: tuple[str, str, str]) -> None:
    _, a, b = test_adapters
    # Each row equals its own run alone within bf16 noise (another batch shape rounds differently,
    # which may flip a near-tie's argmax), and lies far from the runs with the other rows' adapters:
    # whether the rows share a length or are padded.
    names = [None, a, b]
    for texts in ([TEXTS[1]] * 3, [TEXTS[0], TEXTS[1], TEXTS[0]]):
        mixed = hf.logits(texts, names)
        for row, text in enumerate(texts):
            alone = {name: hf.logits([text], name)[0].float() for name in names}
            n = alone[None].shape[0]
            got = mixed[row, :n].float()
            own = (got - alone[names[row]]).abs().max()
            assert own < BATCH_TOL
            assert all((got - alone[other]).abs().max() > 4 * own for other in names if other != names[row])

def test_switching_adapters_never_leaks(hf: HFCausalLM, test_adapters: tuple[str, str, str]) -> None:
    _, a, b = test_adapters
    base = hf.logits(TEXTS[:1])
    with_a = hf.logits(TEXTS[:1], a)
    assert torch.equal(hf.logits(TEXTS[:1]), base)  # right after an adapted request
    assert torch.equal(hf.logits(TEXTS[:1], b), hf.logits(TEXTS[:1], b))
    assert torch.equal(hf.logits(TEXTS[:1], a), with_a)
    with pytest.raises(ValueError):  # a failing forward inside a selection ...
        hf.logits(TEXTS, [a])
    assert torch.equal(hf.logits(TEXTS[:1]), base)  # ... leaves none behind
    # Concurrent requests from two threads, one adapted, one not: each sees only its own.
    results: dict[str, list[torch.Tensor]] = {"base": [], "a": []}

    def worker(key: str, adapter: str | None) -> None:
        for _ in range(4):
            results[key].append(hf.logits(TEXTS[:1], adapter))

    threads = [threading.Thread(target=worker, args=("base", None)), threading.Thread(target=worker, args=("a", a))]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert all(torch.equal(x, base) for x in results["base"])
    assert all(torch.equal(x, with_a) for x in results["a"])


def test_unknown_adapter_is_a_clear_error(hf: HFCausalLM, client: TestClient) -> None:
    with pytest.raises(AdapterNotFoundError, match="not loaded"):
        hf.logits(TEXTS, "no_such_adapter")
    with pytest.raises(AdapterNotFoundError):
        hf.generate(["hi"], max_new_tokens=2, adapter=["no_such_adapter"])
    response = client.post("/answer", json={"text": "What is a thyroid nodule?", "adapter": "no_such_adapter"})
    assert response.status_code == 422 and "not loaded" in response.json()["detail"]


def test_shipped_adapters_load_and_are_trained(hf: HFCausalLM) -> None:
    shipped = {p.stem: AdapterCheckpoint.load(p) for p in shipped_adapters()}
    assert {"qa", "robot"} <= set(shipped)
    for name, ckpt in shipped.items():
        assert ckpt.model_name == hf.name and name in hf.adapters
        assert ckpt.prompt.shape == (24, 10, hf.hidden_size) and ckpt.gate.abs().max() > 0  # trained: gates opened
        assert ckpt.metrics["loss_last"] < ckpt.metrics["loss_first"]


def test_robot_adapter_uses_its_zero_shot_prompt() -> None:
    prompt = adapter_prompt("Check the thyroid.")
    assert prompt.endswith("Request: Check the thyroid.\nSteps: Step 1.") and "Request: Stop, please." not in prompt
    assert "Request: Stop, please." in decomposition_prompt("Check the thyroid.")


def test_responses_name_the_adapter_that_served_them(services) -> None:  # type: ignore[no-untyped-def]
    """The QA adapter answers by default (it measured better), the base model on request, and a robot
    command's route names the adapter its decomposition will actually run with."""
    from server.qa.base_answer import BaseModelQA

    assert (services.qa.default_adapter, services.qa.method) == ("qa", "llama-adapter")
    qa = BaseModelQA(services.llm, max_new_tokens=24, default_adapter=services.qa.default_adapter)  # short: fast
    default = qa.answer("What is a thyroid nodule?")
    assert (default.adapter, default.method) == ("qa", "llama-adapter")
    base = qa.answer("What is a thyroid nodule?", adapter="base")
    assert (base.adapter, base.method) == ("base", "base-model") and base.text != default.text
    route = services.route("Scan the patient's liver and send the report to hepatology.")
    assert route.intent.value == "robot" and route.adapter == services.planner.decompose_adapter


def test_micro_batcher_serves_mixed_adapters_in_one_forward(hf: HFCausalLM, test_adapters: tuple[str, str, str]) -> None:
    """Concurrent generations with different adapters share one batch (one key), each row its own adapter."""
    from server.batching.llm import BatchedLLM
    from server.settings import BatchingSettings

    _, a, _ = test_adapters
    batched = BatchedLLM(hf, BatchingSettings())
    try:
        prompt = hf.chat_prompt("What is a thyroid nodule?")
        got = batched._run(("generate", 6, ()), [[(prompt, None)], [(prompt, a)]])
        assert got == [[x] for x in hf.generate([prompt, prompt], max_new_tokens=6, adapter=[None, a])]
        assert got[0] != got[1]  # the rows really ran with different adapters
        with pytest.raises(AdapterNotFoundError):
            batched.generate([prompt], max_new_tokens=2, adapter="no_such_adapter")
    finally:
        batched.close()


def test_train_adapter_cli_refuses_an_unknown_task() -> None:
    from typer.testing import CliRunner

    from server.cli import app

    result = CliRunner().invoke(app, ["train", "adapter", "vision"])
    assert result.exit_code == 2 and "choose qa or robot" in result.stderr and "Traceback" not in result.output
