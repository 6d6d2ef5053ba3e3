"""The QA adapter's peft LoRA baseline on the real embedded model: its size equals the adapter's prompts,
a short real training run moves it, save/load gives the same logits, and the shared base model (the one
/route, /plan and /answer use) is never touched by peft's injected layers."""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path

import pytest
import torch

from server.bench.understanding_qa import run_qa
from server.llm.adapters import shipped_adapters
from server.llm.adapters.lora import (
    QA_LORA_METHOD,
    SHIPPED_QA_LORA,
    LoraCheckpoint,
    inject_lora,
    lora_backend,
    lora_layers,
    lora_parameters,
)
from server.llm.hf_causal import HFCausalLM
from server.qa.base_answer import BaseModelQA
from server.train.adapter import AdapterTrainConfig, _collate, _encode, qa_pairs, target_loss, train_lora

TEXTS = ["What is a thyroid nodule?", "How should I prepare for an abdominal ultrasound?"]
QA_DATA = Path("data/questions/ultrasound_qa.jsonl")

pytestmark = pytest.mark.model


@pytest.fixture(scope="module")
def hf(llm) -> HFCausalLM:  # type: ignore[no-untyped-def]
    assert isinstance(llm, HFCausalLM)
    return llm


@pytest.fixture(scope="module")
def base_logits(hf: HFCausalLM) -> torch.Tensor:
    """The shared model's logits before any LoRA exists in this process."""
    return hf.logits(TEXTS)


@pytest.fixture(scope="module")
def trained(hf: HFCausalLM, base_logits: torch.Tensor, tmp_path_factory: pytest.TempPathFactory
            ) -> Iterator[tuple[dict, Path]]:
    """A 2-step real training run (short examples, batch 2) on 20 of the project's QA pairs."""
    tmp = tmp_path_factory.mktemp("lora")
    data = tmp / "qa.jsonl"
    data.write_text("".join(line + "\n" for line in QA_DATA.read_text(encoding="utf-8").splitlines()[:20]))
    out = tmp / "qa.pt"
    cfg = AdapterTrainConfig(steps=2, batch_size=2, lr=2e-2, warmup=1, max_tokens=80, checkpoint_every=1)  # prompts: ≤ 48
    metrics = train_lora(hf, "qa", cfg=cfg, data=data, out=out, progress=False)
    yield metrics, out


def test_the_lora_has_the_adapters_parameter_count(hf: HFCausalLM) -> None:
    model = inject_lora(hf.fresh_model(torch.float32), layers=lora_layers(hf.num_layers))
    n_lora = sum(p.numel() for p in lora_parameters(model))
    prompts = 24 * 10 * hf.hidden_size  # the LLaMA-Adapter's prompt vectors (its 216 gates aside)
    assert n_lora == prompts == 138_240
    assert sum(p.numel() for p in model.parameters() if p.requires_grad) == n_lora  # nothing else trains
    names = {n.split(".lora_")[0] for n, _ in model.named_parameters() if "lora_" in n}
    assert len(names) == 48 and all(n.endswith(("q_proj", "v_proj")) for n in names)
    assert min(int(n.split(".")[2]) for n in names) == 6  # the top 24 of 30 layers, as the adapter


def test_untrained_lora_is_the_base_model(hf: HFCausalLM) -> None:
    """B starts at zero, so before a step the injected copy computes the base model's function."""
    model = inject_lora(hf.fresh_model(torch.float32), layers=lora_layers(hf.num_layers))
    plain = hf.fresh_model(torch.float32)
    enc = hf._encode(TEXTS, "right")
    with torch.inference_mode():
        assert torch.equal(model(**enc).logits, plain(**enc).logits)


def test_a_short_real_training_run_moves_the_lora(hf: HFCausalLM, trained: tuple[dict, Path]) -> None:
    metrics, out = trained
    assert metrics["kind"] == "lora" and metrics["parameters"] == 138_240 and metrics["steps"] == 2
    assert metrics["config"]["lr"] == 2e-2 and metrics["n_train"] == 18  # 20 rows, 10 % (2) held out
    ckpt = LoraCheckpoint.load(out)
    assert ckpt.parameters == 138_240 and ckpt.model_name == hf.name and ckpt.metrics["steps"] == 2
    assert json.loads(out.with_suffix(".metrics.json").read_text())["parameters"] == 138_240
    b = [v for k, v in ckpt.state_dict.items() if "lora_B" in k]
    assert len(b) == 48 and all(float(v.abs().max()) > 0 for v in b)  # every B left zero
    # The loss of the trained LoRA on a training batch is no longer the base model's.
    rows = [json.loads(x) for x in QA_DATA.read_text(encoding="utf-8").splitlines()[:4]]
    ids, mask, labels = _collate(_encode(hf, qa_pairs(hf, rows), 80), [0, 1, 2, 3], hf.tokenizer.pad_token_id)
    with torch.inference_mode():
        base = target_loss(hf.fresh_model(torch.float32), ids, mask, labels)
        tuned = target_loss(ckpt.apply_to(hf.fresh_model(torch.float32)), ids, mask, labels)
    assert abs(float(tuned) - float(base)) > 1e-3


def test_save_load_round_trip_gives_identical_logits(hf: HFCausalLM, trained: tuple[dict, Path],
                                                     tmp_path: Path) -> None:
    ckpt = LoraCheckpoint.load(trained[1])
    again = tmp_path / "again.pt"
    ckpt.save(again)
    reloaded = LoraCheckpoint.load(again)
    assert reloaded.state_dict.keys() == ckpt.state_dict.keys()
    assert all(torch.equal(reloaded.state_dict[k], v) for k, v in ckpt.state_dict.items())
    assert torch.equal(lora_backend(hf, reloaded).logits(TEXTS), lora_backend(hf, ckpt).logits(TEXTS))


def test_the_shared_base_model_is_untouched(hf: HFCausalLM, base_logits: torch.Tensor,
                                            trained: tuple[dict, Path]) -> None:
    twin = lora_backend(hf, LoraCheckpoint.load(trained[1]))
    assert not torch.equal(twin.logits(TEXTS), base_logits)  # the LoRA really acts on its copy
    assert torch.equal(hf.logits(TEXTS), base_logits)  # ... and not on the shared model
    assert not any("lora_" in n for n, _ in hf.model.named_modules())
    assert twin.model is not hf.model and twin.adapters == () and twin.tokenizer is hf.tokenizer


def test_a_lora_of_another_model_is_refused(hf: HFCausalLM, trained: tuple[dict, Path]) -> None:
    ckpt = LoraCheckpoint.load(trained[1])
    ckpt.model_name = "hf:some-other-model"
    with pytest.raises(ValueError, match="trained on"):
        lora_backend(hf, ckpt)


def test_run_qa_scores_the_lora_beside_the_base_model(hf: HFCausalLM, trained: tuple[dict, Path]) -> None:
    """The LoRA baseline is one more QA method of the same bench code path (short answers: fast)."""
    rows = [json.loads(x) for x in QA_DATA.read_text(encoding="utf-8").splitlines()[:1]]
    twin = lora_backend(hf, LoraCheckpoint.load(trained[1]))
    report = run_qa(BaseModelQA(hf, max_new_tokens=8), (), rows,
                    extra={QA_LORA_METHOD: BaseModelQA(twin, max_new_tokens=8)})
    assert list(report["methods"]) == ["base", QA_LORA_METHOD]
    for row in report["methods"].values():
        assert 0.0 <= row["rouge_l"] <= 1.0 and len(row["answers"]) == 1 and row["answers"][0]["answer"]


def test_the_shipped_lora_baseline(hf: HFCausalLM) -> None:
    ckpt = LoraCheckpoint.load(SHIPPED_QA_LORA)
    assert ckpt.model_name == hf.name and ckpt.parameters == 138_240
    assert (ckpt.rank, ckpt.targets, ckpt.layers) == (3, ("q_proj", "v_proj"), tuple(range(6, 30)))
    m = ckpt.metrics
    assert (m["steps"], m["config"]["batch_size"], m["n_train"], m["n_test"]) == (80, 8, 646, 72)
    assert m["loss_last"] < m["loss_first"]
    assert SHIPPED_QA_LORA not in shipped_adapters()  # never loaded as a LLaMA-Adapter


def test_train_cli_refuses_an_unknown_kind() -> None:
    from typer.testing import CliRunner

    from server.cli import app

    result = CliRunner().invoke(app, ["train", "adapter", "qa", "--kind", "prefix"])
    assert result.exit_code == 2 and "choose adapter or lora" in result.stderr and "Traceback" not in result.output
