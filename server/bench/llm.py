"""``uspilot bench llm``: how fast the embedded model loads and runs, in fp32 and bf16.

Figures are medians over repeats (ms, tokens/s) plus ratios bf16/fp32 and an accuracy check (top-1
agreement and the largest log-probability gap against fp32), so the default dtype is chosen on data.
"""

from __future__ import annotations

import statistics
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import torch

from server.llm.embedded import ensure_converted, locate_gguf
from server.llm.hf_causal import HFCausalLM
from server.settings import get_settings

_PROMPT = "Scan the patient's liver with the curvilinear probe and send the report to hepatology."
_BATCHES = (1, 8, 32)
_GEN_TOKENS = 48


def _median_s(fn: Callable[[], object], repeats: int) -> float:
    fn()  # warm-up: first calls pay for oneDNN kernel selection
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def _forward(llm: HFCausalLM, texts: list[str]) -> torch.Tensor:
    enc = llm._encode(texts, "right")
    with torch.inference_mode():
        return llm.model(**enc, use_cache=False).logits


def _measure(llm: HFCausalLM, repeats: int) -> tuple[dict, torch.Tensor]:
    """Forward latency per batch size and greedy tokens/s for one dtype, plus reference log-probs."""
    row: dict = {}
    for batch in _BATCHES:
        texts = [_PROMPT] * batch
        row[f"forward_b{batch}_ms"] = round(_median_s(lambda t=texts: _forward(llm, t), repeats) * 1e3, 1)
    prompt = llm.chat_prompt("What does an ultrasound of the liver show?")
    enc = llm._encode([prompt], "left")

    def gen() -> None:
        with torch.inference_mode():
            llm.model.generate(**enc, max_new_tokens=_GEN_TOKENS, min_new_tokens=_GEN_TOKENS,
                               do_sample=False, pad_token_id=llm.tokenizer.pad_token_id)

    row["generate_tokens_per_s"] = round(_GEN_TOKENS / _median_s(gen, repeats), 1)
    return row, torch.log_softmax(_forward(llm, [_PROMPT, prompt]).float(), dim=-1)


def run_llm_bench(repeats: int = 3) -> dict:
    cfg = get_settings().llm
    torch.set_num_threads(cfg.torch_threads)
    gguf = locate_gguf(cfg.gguf_package, cfg.gguf_file)
    report: dict = {"model": gguf.name, "torch_threads": cfg.torch_threads, "repeats": repeats}

    with tempfile.TemporaryDirectory(prefix="uspilot-bench-") as tmp:
        t0 = time.perf_counter()
        ensure_converted(gguf, Path(tmp))
        report["load_cold_s"] = round(time.perf_counter() - t0, 2)
    cached = ensure_converted(gguf, cfg.cache_dir)
    t0 = time.perf_counter()
    HFCausalLM(cached, name="bench", dtype="float32")
    report["load_cached_s"] = round(time.perf_counter() - t0, 2)
    report["load_speedup"] = round(report["load_cold_s"] / max(report["load_cached_s"], 1e-6), 1)

    logits: dict[str, torch.Tensor] = {}
    for dtype in ("float32", "bfloat16"):
        report[dtype], logits[dtype] = _measure(HFCausalLM(cached, name="bench", dtype=dtype), repeats)

    fp32, bf16 = logits["float32"], logits["bfloat16"]
    report["bf16_vs_fp32"] = {
        "top1_agreement": round(float((fp32.argmax(-1) == bf16.argmax(-1)).float().mean()), 4),
        "max_abs_logprob_diff_at_top1": round(float(
            (fp32.gather(-1, fp32.argmax(-1, keepdim=True)) - bf16.gather(-1, fp32.argmax(-1, keepdim=True)))
            .abs().max()), 4),
        **{f"speedup_forward_b{b}": round(report["float32"][f"forward_b{b}_ms"] /
                                          report["bfloat16"][f"forward_b{b}_ms"], 2) for b in _BATCHES},
        "speedup_generate": round(report["bfloat16"]["generate_tokens_per_s"] /
                                  report["float32"]["generate_tokens_per_s"], 2),
    }
    return report
