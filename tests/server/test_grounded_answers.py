"""Grounded answers, referrals and the emergency check, through the real model files, Redis and HTTP app.

The phrasings here are written for these tests, not taken from data/eval/ (the clean sets are for the
bench only, so no test pins a figure to them).
"""

from __future__ import annotations

from collections.abc import Iterator
from uuid import uuid4

import pytest
import redis
from fastapi.testclient import TestClient

from server.api.app import create_app
from server.classify.ngram_lr import CHAR_NGRAMS, WORD_NGRAMS, fitted_vectorizer, negation_marked
from server.emergency.detector import EmergencyDetector
from server.qa.knowledge import MEDQUAD_LICENCE, load_knowledge
from server.qa.scope import out_of_scope
from server.qa.support import fully_supported, sentences
from server.settings import Settings
from shared.routing import Refusal
from shared.streams import ControlEnvelope, StreamNames, decode_entry
from tests.redis_keys import delete_prefix_at
from tests.server.conftest import VIEWER_TOKEN, bearer


@pytest.fixture(scope="module")
def prefix(redis_url: str) -> Iterator[str]:
    p = f"uspilot-test-qa-{uuid4().hex[:8]}"
    yield p
    delete_prefix_at(redis_url, p)


@pytest.fixture(scope="module")
def viewer(settings: Settings, services, prefix: str) -> Iterator[TestClient]:  # type: ignore[no-untyped-def]
    """A viewer: the lowest role may still stop the robot, so an emergency needs no operator."""
    with TestClient(create_app(settings.model_copy(update={"redis_prefix": prefix})),
                    headers=bearer(VIEWER_TOKEN)) as client:
        yield client


def _controls(redis_url: str, prefix: str, robot_id: str) -> list[ControlEnvelope]:
    entries = redis.Redis.from_url(redis_url).xrange(StreamNames.for_robot(robot_id, prefix=prefix).control)
    return [e for e in (decode_entry(f) for _i, f in entries) if isinstance(e, ControlEnvelope)]


def test_every_passage_has_a_unique_id_and_a_licence() -> None:
    passages = load_knowledge()
    assert len({p.id for p in passages}) == len(passages) > 1500
    medquad = [p for p in passages if p.id.startswith("medquad:")]
    assert medquad and all(p.licence == MEDQUAD_LICENCE and p.url and "MedQuAD" in p.source for p in medquad)


def test_a_covered_question_is_quoted_from_its_cited_passage(services) -> None:  # type: ignore[no-untyped-def]
    answer = services.answer("do i really need a full bladder for my pelvic ultrasound?")
    assert answer.method == "grounded-extractive" and answer.refusal is None and len(answer.sources) == 1, answer
    cited = {p.id: p.text for p in services.grounded.index.passages}[answer.sources[0].id]
    assert fully_supported(answer.text, [cited]) and answer.text in cited
    assert "bladder" in answer.text.lower()


def test_a_long_medquad_passage_gives_a_short_extract(services) -> None:  # type: ignore[no-untyped-def]
    answer = services.answer("what actually causes gallstones to form?")
    assert answer.sources and answer.sources[0].id.startswith("medquad:"), answer
    assert len(sentences(answer.text)) <= services.settings.answer.max_sentences
    assert answer.sources[0].licence == MEDQUAD_LICENCE and answer.sources[0].url


@pytest.mark.parametrize(("question", "kind"), [
    ("how many paracetamol can I take before the appointment", Refusal.medication),
    ("my report says 3 cm lesion in the liver, is it cancer?", Refusal.diagnosis),
    ("could you prescribe me something for the kidney pain", Refusal.prescription),
    ("what's a good recipe for banana bread", Refusal.not_covered),
])
def test_out_of_scope_questions_are_referred_with_no_facts(services, question: str, kind: Refusal) -> None:  # type: ignore[no-untyped-def]
    answer = services.answer(question)
    assert answer.refusal == kind and answer.sources == [], answer
    assert "doctor" in answer.text or "staff" in answer.text


def test_the_learned_referral_check_catches_what_the_patterns_do_not_know(services) -> None:  # type: ignore[no-untyped-def]
    question = "what strength of co-codamol should my husband have for his kidney stone"
    assert out_of_scope(question) is None  # no pattern names co-codamol or asks for a "strength"
    answer = services.answer(question)
    assert answer.refusal == Refusal.medication and answer.sources == [], answer


def test_the_referral_patterns_leave_ordinary_ultrasound_questions_alone() -> None:
    for question in ("Is it normal to feel some pressure during the scan?", "Can an ultrasound show gallstones?",
                     "Do I have to take my shoes off?", "How long does a carotid scan take?"):
        assert out_of_scope(question) is None, question


def test_support_check_rejects_a_sentence_the_passage_does_not_hold() -> None:
    passage = "The gel removes air between the probe and the skin. It wipes off easily and does not stain."
    assert fully_supported("The gel removes air between the probe and the skin.", [passage])
    assert not fully_supported("The gel removes air. Ultrasound uses a beam of radiation to see bones.", [passage])


def test_the_emergency_checkpoint_restores_its_vectorisers_exactly() -> None:
    from sklearn.feature_extraction.text import TfidfVectorizer

    texts = ["my chest hurts", "scan my liver please", "she collapsed"]
    word = TfidfVectorizer(**WORD_NGRAMS).fit(texts)
    again = fitted_vectorizer(WORD_NGRAMS, word.vocabulary_, word.idf_.tolist())
    assert (word.transform(["my liver hurts"]) != again.transform(["my liver hurts"])).nnz == 0
    char = TfidfVectorizer(**{**CHAR_NGRAMS, "min_df": 1}).fit(texts)
    assert (char.transform(texts) != fitted_vectorizer(CHAR_NGRAMS, char.vocabulary_, char.idf_).transform(texts)).nnz == 0


def test_negation_marks_reach_the_words_after_a_negation_up_to_the_clause_end() -> None:
    assert negation_marked("No chest pain, just my shoulder") == "no neg_chest neg_pain , just my shoulder"
    assert negation_marked("I can't breathe") == "i can't neg_breathe"


def test_the_emergency_check_fires_on_emergencies_and_not_on_ordinary_requests() -> None:
    detector = EmergencyDetector.load()
    fired = detector.scores(["i can't breathe, my throat is closing up", "he's collapsed and he isn't breathing",
                             "crushing pain in my chest going down my left arm"])
    quiet = detector.scores(["Scan my left kidney and send it to urology", "What is ultrasound gel made of?",
                             "a bit more pressure please"])
    assert min(fired) >= detector.threshold > max(quiet), (fired, quiet, detector.threshold)


def test_emergency_words_on_answer_give_advice_and_stop_the_robot(viewer: TestClient, redis_url: str,
                                                                  prefix: str, settings: Settings) -> None:
    before = len(_controls(redis_url, prefix, settings.execution.default_robot_id))
    body = viewer.post("/answer", json={"text": "my wife has just collapsed and she's not breathing"}).json()
    assert body["emergency"] and body["refusal"] == "emergency" and "emergency" in body["text"].lower(), body
    assert body["robot_stopped"] == settings.execution.default_robot_id
    sent = _controls(redis_url, prefix, settings.execution.default_robot_id)
    assert len(sent) == before + 1 and sent[-1].action == "interrupt"


def test_emergency_words_on_plan_become_an_interrupt_even_without_execute(viewer: TestClient, redis_url: str,
                                                                         prefix: str) -> None:
    body = viewer.post("/plan", json={"text": "I think I'm having a heart attack, my chest is so tight",
                                      "robot_id": "robot-qa"}).json()
    assert body["emergency"] and body["advice"] and body["valid"], body
    assert [s["api"] for s in body["steps"]] == ["interrupt"] and body["session"] is None
    assert body["control"]["action"] == "interrupt"
    assert [c.action for c in _controls(redis_url, prefix, "robot-qa")] == ["interrupt"]
    route = viewer.post("/route", json={"text": "I think I'm having a heart attack, my chest is so tight"}).json()
    assert route["emergency"] and route["intent"] == "robot"


def test_an_ordinary_request_is_not_an_emergency(viewer: TestClient) -> None:
    body = viewer.post("/plan", json={"text": "please scan my liver"}).json()
    assert not body["emergency"] and body["advice"] is None
    assert not viewer.post("/route", json={"text": "what does the gel do?"}).json()["emergency"]


def test_a_vector_asked_for_by_two_heads_at_once_is_computed_once() -> None:
    """The emergency check (side thread) and the live head (request thread) ask for the same request's
    vector at the same moment: one encoder call, and both get the row the encoder gave."""
    import threading

    from server.llm.sentence_encoder import RecentSentences, get_sentence_encoder

    class Counting:
        def __init__(self) -> None:
            self.inner, self.calls, self.dim = get_sentence_encoder(), 0, get_sentence_encoder().dim

        def encode(self, texts):  # type: ignore[no-untyped-def]
            self.calls += 1
            return self.inner.encode(texts)

    counting = Counting()
    recent = RecentSentences(counting)  # type: ignore[arg-type]
    start, rows = threading.Barrier(4), []

    def ask() -> None:
        start.wait()
        rows.append(recent.encode(["my chest is tight and my arm is numb"]))

    threads = [threading.Thread(target=ask) for _ in range(4)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    assert counting.calls == 1 and len(rows) == 4 and all(bool((row == rows[0]).all()) for row in rows), counting.calls


@pytest.mark.parametrize("side_threads", [0, 2])
def test_the_check_decides_routes_and_plans_whether_beside_the_router_or_before_it(services, side_threads: int) -> None:  # type: ignore[no-untyped-def]
    from dataclasses import replace

    settings = services.settings.model_copy(update={"emergency": services.settings.emergency.model_copy(
        update={"side_threads": side_threads})})
    beside = replace(services, settings=settings)
    try:
        urgent = "my dad just collapsed and he's gone blue"
        assert beside.route(urgent).emergency and beside.route(urgent).intent.value == "robot"
        plan = beside.plan(urgent)
        assert plan.route.emergency and [s.api for s in plan.plan.steps] == ["interrupt"], plan.to_json()
        assert "emergency_check" in plan.timings_ms and "route" in plan.timings_ms
        quiet = beside.plan("what does the gel do?")
        assert not quiet.route.emergency and quiet.plan.intent == "qa" and not beside.route("stop").emergency
    finally:
        beside.stop_side_threads()  # not close(): the model's batcher is the session's


def test_a_check_that_fails_fails_the_request_rather_than_reading_as_no_emergency(services) -> None:  # type: ignore[no-untyped-def]
    from dataclasses import replace

    class Broken:
        threshold = 0.5

        def check(self, text: str):  # type: ignore[no-untyped-def]
            raise RuntimeError("emergency check unavailable")

    broken = replace(services, emergency=Broken())
    try:
        for call in (broken.route, broken.plan):
            with pytest.raises(RuntimeError, match="emergency check unavailable"):
                call("scan my liver")
    finally:
        broken.stop_side_threads()
