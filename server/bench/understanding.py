"""``uspilot bench understanding``: the paper's evaluation of the understanding side, in one run.

Three sections, each selectable (``sections``):

* ``router`` — the router table (``understanding_router``): the shipped hidden-state router against
  the zero-shot prompted baseline, the ``semantic-router`` library and the direct fine-tune (LoRA);
* ``success`` — the success-rate table (``understanding_success``): the full pipeline
  (``Services.plan``) on the Instruction Set's test requests by group;
* ``qa`` — answer quality on held-out ultrasound questions (``understanding_qa``) for every QA method:
  the base model, the loaded QA adapters (``llm.adapters``) and the same-size peft LoRA baseline
  (``qa-lora``, on its own model copy: :func:`qa_baselines`).

``limit`` makes a quick run: that many rows per router class, per success group and QA questions.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from server.bench.understanding_qa import heldout, load_qa, run_qa
from server.bench.understanding_router import eval_sample, score_method
from server.bench.understanding_success import load_rows, run_success
from server.llm.adapters.lora import QA_LORA_METHOD, SHIPPED_QA_LORA, LoraCheckpoint, lora_backend
from server.llm.base import compute_dtype, feature_precision
from server.router.hidden_state import CLASSES, HiddenStateRouter, RouterCheckpoint
from server.router.hidden_state import SHIPPED as ROUTER_SHIPPED
from server.router.prompted import PromptedRouter
from server.train.direct_router import router_split

SECTIONS = ("router", "success", "qa")
QUESTION_SET = Path("data/build/question_set.jsonl")
#: Rows per class of the router table on a full run (600 in all).
ROUTER_PER_CLASS = 200

Progress = Callable[[str], None] | None


def _hidden_state_router(services) -> HiddenStateRouter:  # type: ignore[no-untyped-def]
    if isinstance(services.router, HiddenStateRouter):
        return services.router
    return HiddenStateRouter(services.llm, RouterCheckpoint.load(ROUTER_SHIPPED))


def _classes_of(router: HiddenStateRouter, texts: list[str], abstain: bool) -> list[str]:
    probs = router.probabilities(texts)
    out = []
    for p in probs:
        out.append("unsure" if abstain and float(p.max()) < router.checkpoint.threshold else CLASSES[int(p.argmax())])
    return out


def run_router_section(services, rows: list[dict[str, Any]], *, per_class: int = ROUTER_PER_CLASS,  # type: ignore[no-untyped-def]
                       seed: int = 0, index_limit: int | None = None, progress: Progress = None) -> dict[str, Any]:
    """Every router on the same sample. ``index_limit`` caps the semantic-router utterances per class
    (tests only; the bench indexes the whole training part of the router split)."""
    from server.router.direct_finetune import SHIPPED as DIRECT_SHIPPED
    from server.router.direct_finetune import DirectCheckpoint, DirectFinetuneRouter
    from server.router.semantic import SemanticRouterBaseline

    sample = eval_sample(rows, per_class, seed)
    texts, gold = [r["instruction"] for r in sample], [r["class"] for r in sample]
    train, held = router_split(rows, seed)
    out: dict[str, Any] = {"split": "test", "n": len(sample), "per_class": per_class, "seed": seed,
                           "n_router_train": len(train), "n_router_heldout": len(held), "methods": {}}

    def note(msg: str) -> None:
        if progress:
            progress(msg)

    note("router: hidden-state")
    router = _hidden_state_router(services)
    out["methods"]["hidden-state-mlp"] = score_method(
        "hidden-state-mlp", gold, lambda t: _classes_of(router, t, abstain=True), texts,
        argmax=lambda t: _classes_of(router, t, abstain=False), extra={"threshold": router.checkpoint.threshold})

    note("router: zero-shot prompted")
    prompted = PromptedRouter(services.llm)
    out["methods"]["zero-shot-prompted"] = score_method(
        "zero-shot-prompted", gold, lambda t: [prompted.route(x).intent.value for x in t], texts, three_class=False)

    note("router: semantic-router (building the index)")
    if index_limit:
        train = [r for c in CLASSES for r in [x for x in train if x["class"] == c][:index_limit]]
    t0 = time.perf_counter()
    semantic = SemanticRouterBaseline([r["instruction"] for r in train], [r["class"] for r in train])
    fit = semantic.fit([r["instruction"] for r in held], [r["class"] for r in held])
    build_s = round(time.perf_counter() - t0, 1)
    choices: dict[str, Any] = {}

    def semantic_classify(t: list[str]) -> list[str | None]:
        choices["all"] = semantic.choices(t)
        return [name if conf >= semantic.abstain_below else None for name, conf in choices["all"]]

    out["methods"]["semantic-router"] = score_method(
        "semantic-router", gold, semantic_classify, texts, argmax=lambda t: [n for n, _ in choices["all"]],
        extra={"fit": fit, "n_utterances": len(train), "build_seconds": build_s, "encoder": "all-MiniLM-L6-v2",
               "top_k": semantic.top_k, "library": semantic.library_version})

    note("router: direct fine-tune")
    if DIRECT_SHIPPED.is_file():
        ckpt = DirectCheckpoint.load(DIRECT_SHIPPED)
        direct = DirectFinetuneRouter(services.llm.model_dir, ckpt)
        out["methods"]["direct-finetune-lora"] = score_method(
            "direct-finetune-lora", gold, direct.classify, texts,
            extra={"train_metrics": {k: v for k, v in ckpt.metrics.items() if not k.startswith("loss")}})
    else:
        out["methods"]["direct-finetune-lora"] = {"missing": f"{DIRECT_SHIPPED} not found: run "
                                                             "`uspilot train direct-router`"}
    return out


def qa_baselines(services, progress: Progress = None) -> dict[str, Any]:  # type: ignore[no-untyped-def]
    """The QA baselines that run on a backend of their own: the shipped peft LoRA (``qa-lora``) on a
    fresh copy of the model (the shared one, serving every other section, is left as it is).
    Empty when the checkpoint is missing or the backend is not an in-process model."""
    from server.llm.hf_causal import HFCausalLM
    from server.qa.base_answer import BaseModelQA

    llm = getattr(services.llm, "inner", services.llm)  # the micro-batcher wraps the in-process model
    if not SHIPPED_QA_LORA.is_file() or not isinstance(llm, HFCausalLM):
        return {}
    if progress:
        progress("QA: loading the LoRA baseline on its own model copy")
    twin = lora_backend(llm, LoraCheckpoint.load(SHIPPED_QA_LORA))
    return {QA_LORA_METHOD: BaseModelQA(twin, max_new_tokens=services.qa.max_new_tokens)}


def run_understanding(services, *, sections: Sequence[str] = SECTIONS, limit: int | None = None,  # type: ignore[no-untyped-def]
                      skip: int = 0, question_set: Path = QUESTION_SET, records: Path | None = None,
                      decompose_adapter: str | None = None, progress: Progress = None) -> dict[str, Any]:
    """The report: the model, the run's settings and one entry per requested section.

    ``decompose_adapter`` runs the success table's decomposition with that knowledge adapter (the
    paper's "robot adapter subtasks") instead of the configured one. ``skip``: the success table passes
    over the first ``skip`` requests of each group (a slice held out from the default run)."""
    unknown = [s for s in sections if s not in SECTIONS]
    if unknown:
        raise ValueError(f"unknown sections: {', '.join(unknown)} (choose from {', '.join(SECTIONS)})")
    if decompose_adapter is not None:
        if not hasattr(services.planner, "decompose_adapter"):
            raise ValueError(f"the {services.planner.method} planner takes no decomposition adapter")
        services.planner.decompose_adapter = services.llm.resolve_adapter(decompose_adapter) or "base"
    report: dict[str, Any] = {"model": services.llm.name, "adapters": list(services.llm.adapters),
                              "route_method": services.router.method, "planner": services.planner.method,
                              "decompose_adapter": getattr(services.planner, "decompose_adapter", "base"),
                              "decompose_shots": "retrieved" if getattr(services.planner, "exemplars", None) else "fixed",
                              "bridge_gaps": bool(getattr(services.planner, "bridge", False)),
                              "mentions": getattr(services.planner, "mention_mode", "none"),
                              "dtype": compute_dtype(services.llm), "features": feature_precision(services.llm),
                              "limit": limit, "skip": skip, "sections": list(sections)}
    t0 = time.perf_counter()
    if "router" in sections:
        from server.train.router import load_question_set

        report["router"] = run_router_section(services, load_question_set(question_set),
                                              per_class=limit or ROUTER_PER_CLASS, progress=progress)
    if "success" in sections:
        report["success"] = run_success(lambda t: services.plan(t).to_json(), load_rows(), limit=limit, skip=skip,
                                        records_path=records, progress=progress)
    if "qa" in sections:
        extra = qa_baselines(services, progress)
        report["qa"] = run_qa(services.qa, services.llm.adapters, heldout(load_qa()), limit=limit, extra=extra,
                              progress=progress)
        if not extra:
            why = (f"{SHIPPED_QA_LORA} not found: run `uspilot train adapter qa --kind lora`"
                   if not SHIPPED_QA_LORA.is_file() else "needs an in-process model (embedded or hf backend)")
            report["qa"]["missing"] = {QA_LORA_METHOD: why}
    report["seconds"] = round(time.perf_counter() - t0, 1)
    return report
