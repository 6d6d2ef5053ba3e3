"""The trained live-command head: shipped behaviour, its place in ``Services.plan``, the shared feature cache,
the checkpoint round trip and a small real training run."""

from __future__ import annotations

import dataclasses
import json
import threading
from pathlib import Path

import pytest
import torch

from server.planner.live_head import LIVE_CLASSES, SHIPPED, STOP_DIRECTION, LiveCommandHead, LiveHeadCheckpoint
from server.router.hidden_state import FeatureCache, HiddenStateRouter
from server.router.prompted import PromptedRouter
from server.services import Services, build_live_head
from shared.routing import Intent

pytestmark = pytest.mark.model


class CountingLLM:
    """The real backend, counting hidden-state forwards (every other call passes straight through)."""

    def __init__(self, inner: object) -> None:
        self.inner = inner
        self.hidden_calls = 0
        self._lock = threading.Lock()

    def hidden_states(self, texts, layers):  # type: ignore[no-untyped-def]
        with self._lock:
            self.hidden_calls += 1
        return self.inner.hidden_states(texts, layers)  # type: ignore[attr-defined]

    def __getattr__(self, name: str) -> object:
        return getattr(self.inner, name)


@pytest.fixture(scope="module")
def head(services: Services) -> LiveCommandHead:
    assert isinstance(services.live_head, LiveCommandHead), "the shipped live head must be in use by default"
    return services.live_head


def test_shipped_checkpoint_describes_itself(services: Services) -> None:
    ckpt = LiveHeadCheckpoint.load(SHIPPED)
    assert ckpt.classes == LIVE_CLASSES and ckpt.hidden_size == services.llm.hidden_size
    assert isinstance(services.router, HiddenStateRouter) and ckpt.layer == services.router.checkpoint.layer
    assert 0.5 <= ckpt.threshold <= 1.0
    # It reads the sentence vector beside the LLM features, and says which features it was trained on.
    assert ckpt.sentence_dim == 384 and ckpt.metrics["sentence_dim"] == 384
    assert ckpt.metrics["features"] in ("int8", "float32", "bfloat16")
    # Confident fires are right (the threshold keeps 0.98 on val; on test the two wrong fires both press
    # less), no stop request moves the probe, and the rest falls back to the detector.
    test = ckpt.metrics["test"]
    assert test["live_precision"] >= 0.95 and test["live_recall"] > 0.7 and test["stop_requests_to_motion"] == 0
    assert test["false_live_rate_questions"] < 0.05 and test["false_live_rate_examination"] < 0.01


def test_shipped_head_maps_live_commands_and_leaves_the_rest(head: LiveCommandHead) -> None:
    assert head.detect("that hurts") == "decrease_force"
    assert head.detect("pause for a moment") in STOP_DIRECTION
    assert head.decision("stop").label in STOP_DIRECTION  # leans stop; below the threshold the detector decides
    assert head.detect("Scan my liver please") is None
    assert head.detect("What does a hypoechoic thyroid nodule mean?") is None


def test_plan_for_pain_is_one_decrease_force_step(services: Services) -> None:
    result = services.plan("that hurts")
    assert [s.api for s in result.plan.steps] == ["decrease_force"] and result.plan.edges == []
    assert result.route.intent == Intent.robot and result.plan.intent == "robot" and result.valid
    assert "live_check" in result.timings_ms and "decompose" not in result.timings_ms


def test_a_bare_stop_is_one_stop_direction_step(services: Services) -> None:
    result = services.plan("stop")
    assert [s.api for s in result.plan.steps][:1] and result.plan.steps[0].api in STOP_DIRECTION
    assert len(result.plan.steps) == 1 and result.route.intent == Intent.robot
    assert "decompose" not in result.timings_ms


def test_routing_and_live_check_share_one_forward(services: Services, head: LiveCommandHead) -> None:
    counting = CountingLLM(services.llm)
    cache = FeatureCache()
    router = HiddenStateRouter(counting, services.router.checkpoint, cache=cache)  # type: ignore[arg-type]
    live = LiveCommandHead(counting, head.checkpoint, cache=cache)  # type: ignore[arg-type]
    fresh = dataclasses.replace(services, router=router, live_head=live)
    fresh.plan("ouch, that hurts")
    assert counting.hidden_calls == 1
    fresh.plan("What does a hypoechoic thyroid nodule mean?")  # the qa path: live check + route
    assert counting.hidden_calls == 2 and cache.hits >= 2


def test_no_head_with_the_zero_shot_router(services: Services) -> None:
    settings = services.settings.model_copy(update={"router": services.settings.router.model_copy(
        update={"method": "zero-shot"})})
    assert build_live_head(settings, services.llm, services.graph, PromptedRouter(services.llm)) is None


def test_checkpoint_round_trip_gives_identical_probabilities(services: Services, head: LiveCommandHead,
                                                             tmp_path: Path) -> None:
    path = tmp_path / "live.pt"
    head.checkpoint.save(path)
    cache = FeatureCache()
    texts = ["that hurts", "Scan my liver please"]
    before = LiveCommandHead(services.llm, head.checkpoint, cache=cache).probabilities(texts)
    after = LiveCommandHead(services.llm, LiveHeadCheckpoint.load(path), cache=cache).probabilities(texts)
    assert torch.equal(before, after)


def test_training_runs_end_to_end(services: Services, tmp_path: Path) -> None:
    from server.train.live import load_live_rows, load_probes, train_live

    rows = load_live_rows()
    small = []
    for split, per_class in (("train", 6), ("val", 2), ("test", 2)):
        for label in LIVE_CLASSES:
            picked = [r for r in rows if r["split"] == split and r["label"] == label and len(r["text"]) < 60]
            small += picked[:per_class * (3 if label == "none" else 1)]
    small.append(next(r for r in rows if r["source"] == "question" and r["split"] == "test"))
    out = tmp_path / "live.pt"
    ckpt = train_live(services.llm, small, layer=20, probes=load_probes()[:4], epochs=5, phrases=("that hurts",),
                      out=out)
    assert out.is_file() and json.loads(out.with_suffix(".metrics.json").read_text())["n"]["train"] == 48
    assert 0.5 <= ckpt.threshold <= 1.0 and set(ckpt.metrics["phrases"]) == {"that hurts"}
    assert "false_live_rate_questions" in ckpt.metrics["test"] and ckpt.metrics["probes"]["n"] == 4
    reloaded = LiveCommandHead(services.llm, LiveHeadCheckpoint.load(out))
    assert reloaded.probabilities(["stop"]).shape == (1, len(LIVE_CLASSES))
    assert ckpt.sentence_dim == reloaded.encoder.dim == 384  # type: ignore[union-attr]
    assert reloaded.features(["stop"]).shape == (1, services.llm.hidden_size + 384)

    plain = train_live(services.llm, small, layer=20, epochs=2, phrases=(), sentence=False)
    assert plain.sentence_dim == 0 and plain.input_size == services.llm.hidden_size
    assert LiveCommandHead(services.llm, plain).encoder is None


def test_the_extra_phrases_train_only_and_none_paraphrases_a_judged_row(tmp_path: Path) -> None:
    """The hand-written extra live commands join the train split only, and one too close to a val or
    test request (all-MiniLM-L6-v2 cosine ≥ EXTRA_MAX_COSINE) is left out; a malformed line is an error."""
    from server.llm.sentence_encoder import get_sentence_encoder
    from server.train.live import EXTRA_FILE, EXTRA_MAX_COSINE, REPO_DATA, load_extra_rows, load_live_rows

    rows = load_live_rows(extra=True)
    extra = [r for r in rows if r["source"] == "extra"]
    assert len(extra) >= 100 and {r["split"] for r in extra} == {"train"}
    assert {r["label"] for r in extra} == set(LIVE_CLASSES[1:])
    judged = [r["text"] for r in rows if r["split"] != "train"]
    encoder = get_sentence_encoder()
    nearest = (encoder.encode([r["text"] for r in extra]) @ encoder.encode(judged).T).max(dim=1).values
    assert float(nearest.max()) < EXTRA_MAX_COSINE
    # The rule does bite: a judged row itself, offered as an extra phrase, is left out.
    folder = tmp_path / "data"
    (folder / EXTRA_FILE).parent.mkdir(parents=True)
    (folder / EXTRA_FILE).write_text(json.dumps({"text": judged[0], "api": "interrupt"}) + "\n"
                                     + json.dumps({"text": "Hold the arm still while I take my jumper off.",
                                                   "api": "interrupt"}) + "\n")
    kept, dropped = load_extra_rows(folder, judged)
    assert dropped == [judged[0]] and [r["text"] for r in kept] == ["Hold the arm still while I take my jumper off."]
    (folder / EXTRA_FILE).write_text(json.dumps({"text": "press", "api": "press_harder"}) + "\n")
    with pytest.raises(ValueError, match="api among"):
        load_extra_rows(folder, judged)
    assert len(load_live_rows(REPO_DATA)) == len(rows) - len(extra)  # opt-in: the shipped head has none


def test_a_head_refuses_an_encoder_of_another_size(services: Services, head: LiveCommandHead) -> None:
    ckpt = dataclasses.replace(head.checkpoint, sentence_dim=head.checkpoint.sentence_dim + 1)
    with pytest.raises(ValueError, match="sentence vector"):
        LiveCommandHead(services.llm, ckpt)


def test_stop_direction_fires_below_the_strict_threshold_motion_does_not(head: LiveCommandHead) -> None:
    assert head.stop_threshold < head.threshold
    k = {c: i for i, c in enumerate(head.classes)}
    between = (head.stop_threshold + head.threshold) / 2

    def probs(label: str, p: float) -> torch.Tensor:
        out = torch.full((len(head.classes),), (1 - p) / (len(head.classes) - 1))
        out[k[label]] = p
        return out

    assert head.decide(probs("decrease_force", between)).api == "decrease_force"
    assert head.decide(probs("interrupt", between)).api == "interrupt"
    assert head.decide(probs("increase_force", between)).api is None  # pressing harder needs certainty
    assert head.decide(probs("continue", between)).api is None
    assert head.decide(probs("decrease_force", head.stop_threshold - 0.01)).api is None
    # The phrase the strict threshold used to miss: a patient in pain mid-scan.
    assert head.detect("ouch, that hurts") == "decrease_force"


def test_route_agrees_with_plan_on_a_live_command(services: Services) -> None:
    # A router that abstains on everything: the head alone turns a live command into a robot route.
    strict = HiddenStateRouter(services.llm, dataclasses.replace(services.router.checkpoint, threshold=1.01),
                               cache=services.router.cache)
    abstaining = dataclasses.replace(services, router=strict)
    routed = abstaining.route("that hurts")
    assert routed.intent.value == "robot" and routed.method == "hidden-state-mlp+live-head-mlp"
    assert abstaining.plan("that hurts").route.intent.value == "robot"
    assert abstaining.route("What does an enlarged spleen mean?").intent.value == "unsure"  # not a live command


def test_the_fallback_errs_only_toward_stopping() -> None:
    """Below the head's threshold the noisy-channel detector decides, but never toward a probe-moving
    control (only the head's confident decision moves the probe), and a head leaning to stop gets its stop."""
    from server.planner.live_head import LiveDecision, safe_fallback

    lean_less = LiveDecision(label="decrease_force", confidence=0.67, api=None)
    assert safe_fallback(lean_less, "increase_force") == "decrease_force"  # "Back off 2 newtons."
    assert safe_fallback(lean_less, None) == "decrease_force"
    assert safe_fallback(LiveDecision("emergency_stop", 0.73, None), None) == "emergency_stop"  # "Abort!"
    lean_more = LiveDecision(label="increase_force", confidence=0.54, api=None)
    # Even when both lean to press harder: in bf16 they did so for "Back off 2 newtons."
    assert safe_fallback(lean_more, "increase_force") is None
    assert safe_fallback(lean_more, "continue") is None  # a probe-moving pick the head did not make
    assert safe_fallback(lean_more, None) is None
    assert safe_fallback(lean_more, "interrupt") == "interrupt"  # the detector may always err safe
    assert {"increase_force", "continue"}.isdisjoint(STOP_DIRECTION)


def test_uncertain_stop_requests_through_the_pipeline(services: Services) -> None:
    """Found by `uspilot bench understanding`: these once became increase_force and a whole scan.

    "Abort!" must stop. "Back off 2 newtons." must never press harder. The head leans increase_force
    on it (0.86, below its threshold), so what it becomes is up to the detector: decrease_force in
    float32, and in bf16 (where the detector agrees with the head) the normal route, a plan an
    operator must still approve."""
    result = services.plan("Abort!")
    assert [s.api for s in result.plan.steps] == ["emergency_stop"] and result.route.intent == Intent.robot
    backoff = [s.api for s in services.plan("Back off 2 newtons.").plan.steps]
    assert backoff and not {"increase_force", "continue"} & set(backoff)
    assert len(backoff) > 1 or backoff[0] in STOP_DIRECTION
