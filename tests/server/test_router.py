"""The trained hidden-state router: the shipped checkpoint, abstention, and the training command itself."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import pytest

from server.router.hidden_state import CLASSES, SHIPPED, HiddenStateRouter, RouterCheckpoint
from server.services import Services
from shared.routing import Intent

pytestmark = pytest.mark.model
DATA = Path(__file__).resolve().parents[2] / "data"


@pytest.fixture(scope="module")
def router(services: Services) -> HiddenStateRouter:
    assert isinstance(services.router, HiddenStateRouter), "the trained router must be the default"
    return services.router


def test_shipped_checkpoint_describes_itself() -> None:
    ckpt = RouterCheckpoint.load(SHIPPED)
    assert ckpt.hidden_size == 576 and 0 < ckpt.layer <= 30
    assert 0.3 <= ckpt.threshold < 1.0
    assert ckpt.metrics["accuracy"] > 0.8  # measured on the Question Set's test split at training time


@pytest.mark.parametrize(("text", "intent", "cls"), [
    ("What is the capital of France?", Intent.qa, "general"),
    ("Write a short poem about the sea.", Intent.qa, "general"),
    ("What does a hypoechoic thyroid nodule mean?", Intent.qa, "medical"),
    ("Scan the patient's liver and send the report to hepatology.", Intent.robot, "robot"),
    ("My upper right belly hurts after fatty meals, can you check?", Intent.robot, "robot"),
])
def test_routes_clear_requests(router: HiddenStateRouter, text: str, intent: Intent, cls: str) -> None:
    result = router.route(text)
    assert result.intent == intent, result
    assert max(result.scores, key=result.scores.get) == cls
    assert set(result.scores) == set(CLASSES) and sum(result.scores.values()) == pytest.approx(1, abs=1e-4)


def test_abstains_below_the_calibrated_confidence(router: HiddenStateRouter, services: Services) -> None:
    # A threshold no softmax can reach (the layer-6 router is ~1.0 sure of a plain scan request).
    strict = HiddenStateRouter(services.llm, dataclasses.replace(router.checkpoint, threshold=1.01))
    result = strict.route("Scan the patient's liver and send the report to hepatology.")
    assert result.intent == Intent.unsure and result.adapter is None
    plan = dataclasses.replace(services, router=strict).plan("Scan the patient's liver.")
    assert plan.route.intent == Intent.unsure and plan.plan.steps == []


def test_checkpoint_for_another_model_is_refused(router: HiddenStateRouter, services: Services) -> None:
    with pytest.raises(ValueError, match="hidden size"):
        HiddenStateRouter(services.llm, dataclasses.replace(router.checkpoint, hidden_size=4096))


def test_training_command_produces_a_working_checkpoint(services: Services, tmp_path: Path) -> None:
    """A small real run: project-owned texts of each class, real features, a saved checkpoint and metrics."""
    from server.train.router import train_router

    robot = [json.loads(x)["instruction"] for x in (DATA / "instructions" / "handwritten.jsonl").open()][:40]
    medical = [json.loads(x)["question"] for x in (DATA / "questions" / "ultrasound_qa.jsonl").open()][:40]
    general = ["Write a haiku about autumn.", "What is the capital of Italy?", "Explain recursion simply.",
               "Translate 'good morning' into German.", "Give me three tips for a job interview.",
               "Summarise the plot of Hamlet.", "How do I boil an egg?", "What is 17 times 23?",
               "Suggest a name for a bakery.", "Write a limerick about a cat."] * 4
    rows = [{"instruction": t, "class": c, "split": "router_train" if i < 30 else "test"}
            for c, texts in (("general", general), ("medical", medical), ("robot", robot))
            for i, t in enumerate(texts)]
    out = tmp_path / "router.pt"
    ckpt = train_router(services.llm, rows, layer=20, epochs=20, eval_limit=0, out=out)
    assert out.is_file() and out.with_suffix(".metrics.json").is_file()
    assert ckpt.metrics["n_test"] == 30 and ckpt.metrics["accuracy"] >= 0.7
    reloaded = HiddenStateRouter(services.llm, RouterCheckpoint.load(out))
    assert reloaded.route("What is the capital of Spain?").scores["general"] > 0.5
