"""Builds the configured backend once per process (invariant: heavy resources load once)."""

from __future__ import annotations

import threading
from typing import Any

import torch

from server.llm.base import LLMBackend, ModelNotAvailableError
from server.settings import LLMSettings

_lock = threading.Lock()
_loaded: dict[str, LLMBackend] = {}


def _hf_options(cfg: LLMSettings) -> dict[str, Any]:
    """The settings an in-process model takes, the same for the embedded model and a local checkpoint."""
    return {"dtype": cfg.dtype, "device": cfg.device, "max_new_tokens": cfg.max_new_tokens,
            "max_input_tokens": cfg.max_input_tokens, "attn_implementation": cfg.attn_implementation,
            "prompt_lookup_tokens": cfg.prompt_lookup_tokens, "feature_quantization": cfg.feature_quantization}


def load_backend(cfg: LLMSettings) -> LLMBackend:
    """A fresh backend for ``cfg`` (use :func:`get_backend` to share one per process)."""
    torch.set_num_threads(cfg.torch_threads)
    if cfg.backend == "embedded":
        from server.llm.embedded import ensure_converted, locate_gguf
        from server.llm.hf_causal import HFCausalLM

        gguf = locate_gguf(cfg.gguf_package, cfg.gguf_file)
        return _with_adapters(HFCausalLM(ensure_converted(gguf, cfg.cache_dir), name=f"embedded:{gguf.stem}",
                                         **_hf_options(cfg)), cfg)
    if cfg.backend == "hf":
        from server.llm.hf_causal import HFCausalLM

        if cfg.model_path is None or not (cfg.model_path / "config.json").is_file():
            raise ModelNotAvailableError(
                f"USPILOT_LLM__MODEL_PATH={cfg.model_path} is not a Hugging Face checkpoint folder "
                "(it needs config.json and weights; download one with `huggingface-cli download`)")
        return _with_adapters(HFCausalLM(cfg.model_path, name=f"hf:{cfg.model_path.name}", **_hf_options(cfg)), cfg)
    from server.llm.openai_http import OpenAICompatibleLLM

    return OpenAICompatibleLLM(cfg.openai_base_url, cfg.openai_model, cfg.openai_api_key, cfg.openai_timeout_s,
                               cfg.max_new_tokens)


def _with_adapters(llm, cfg: LLMSettings):  # type: ignore[no-untyped-def]
    """``llm`` with its knowledge adapters attached: the configured checkpoints (an error if one does not
    fit the model), or the shipped ones that were trained on this model (others are skipped: they
    belong to the embedded model, and an 8B checkpoint has its own)."""
    from server.llm.adapters import AdapterCheckpoint, shipped_adapters

    if cfg.adapters is not None:
        missing = [p for p in cfg.adapters if not p.is_file()]
        if missing:
            raise ModelNotAvailableError(f"adapter checkpoints not found: {', '.join(map(str, missing))}")
        llm.load_adapters(cfg.adapters)
        return llm
    fitting = [p for p in shipped_adapters() if AdapterCheckpoint.load(p).model_name == llm.name]
    llm.load_adapters(fitting)
    return llm


def get_backend(cfg: LLMSettings) -> LLMBackend:
    """The process-wide backend for ``cfg``, loaded on first use."""
    key = cfg.model_dump_json()
    with _lock:
        if key not in _loaded:
            _loaded[key] = load_backend(cfg)
        return _loaded[key]
