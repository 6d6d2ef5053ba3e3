"""The HTTP service against the real model and the real Redis: answers, and 4xx for bad input."""

from __future__ import annotations

import pytest
from fastapi.testclient import TestClient

pytestmark = pytest.mark.model


def test_health_reports_model_graph_and_redis(client: TestClient) -> None:
    body = client.get("/health").json()
    assert body["status"] == "ok" and body["redis"] is True
    assert body["model"].startswith("embedded:SmolLM2")
    assert body["graph_id"] == "ultrasound"
    assert body["methods"] == {"route": "hidden-state-mlp", "plan": "llmeg:aligned", "answer": "llama-adapter"}


def test_route_endpoint(client: TestClient) -> None:
    resp = client.post("/route", json={"text": "What is the capital of France?"})
    assert resp.status_code == 200
    body = resp.json()
    assert body["intent"] == "qa" and set(body["scores"]) == {"general", "medical", "robot"}
    assert body["scores"]["general"] == max(body["scores"].values())
    assert body["timings_ms"]["route"] > 0


def test_plan_endpoint_for_a_command(client: TestClient) -> None:
    body = client.post("/plan", json={"text": "Scan the patient's liver and send the report to hepatology."}).json()
    assert body["intent"] == "robot"
    assert body["steps"] and all(set(s) == {"api", "args"} for s in body["steps"])
    assert body["edges"] == [[i, i + 1] for i in range(len(body["steps"]) - 1)]
    assert body["valid"] == (body["violations"] == [])
    assert {"route", "live_check", "decompose", "select", "validate"} <= set(body["timings_ms"])


def test_plan_endpoint_for_a_question_has_no_steps(client: TestClient) -> None:
    body = client.post("/plan", json={"text": "What is the capital of France?"}).json()
    assert body["intent"] == "qa" and body["steps"] == [] and body["edges"] == []


def test_answer_endpoint(client: TestClient) -> None:
    body = client.post("/answer", json={"text": "What is an ultrasound gel for?"}).json()
    assert body["method"] == "grounded-extractive" and body["sources"], body  # the default: quoted, with sources
    adapted = client.post("/answer", json={"text": "What is an ultrasound gel for?", "adapter": "qa"}).json()
    assert adapted["text"] and adapted["method"] == "llama-adapter" and adapted["adapter"] == "qa"
    assert adapted["sources"] == []  # a generated answer cites nothing
    base = client.post("/answer", json={"text": "What is an ultrasound gel for?", "adapter": "base"}).json()
    assert base["text"] and base["method"] == "base-model" and base["adapter"] == "base"


@pytest.mark.parametrize("path", ["/route", "/plan", "/answer"])
def test_bad_input_is_a_4xx_with_a_reason(client: TestClient, path: str) -> None:
    empty = client.post(path, json={"text": "   "})
    assert empty.status_code == 422 and "empty" in empty.json()["detail"]
    long = client.post(path, json={"text": "x" * 4001})
    assert long.status_code == 413 and "4000" in long.json()["detail"]
    not_json = client.post(path, content=b"scan my liver", headers={"content-type": "application/json"})
    assert not_json.status_code == 422
    missing = client.post(path, json={"query": "scan"})
    assert missing.status_code == 422 and missing.json()["detail"][0]["loc"] == ["body", "text"]
    wrong_type = client.post(path, json={"text": 12})
    assert wrong_type.status_code == 422
    huge = client.post(path, content=b"{" + b" " * 70_000 + b"}", headers={"content-type": "application/json"})
    assert huge.status_code == 413 and "65536" in huge.json()["detail"]


def _chunks(total: int, size: int = 16 * 1024):  # type: ignore[no-untyped-def]
    """A JSON body of about ``total`` bytes sent chunked (a generator: no Content-Length header)."""
    yield b'{"text": "'
    for _ in range(total // size):
        yield b"x" * size
    yield b'"}'


@pytest.mark.parametrize("path", ["/route", "/execute"])
def test_a_chunked_body_over_the_limit_is_refused_without_reading_it_all(client: TestClient, path: str) -> None:
    """Issue 21, defect 1: the limit counted only Content-Length, so a chunked 1 MB body got 200 (or 202), and
    a 200 MB one without a token was read whole before the 401."""
    resp = client.post(path, content=_chunks(1024 * 1024), headers={"content-type": "application/json"})
    assert resp.status_code == 413 and "65536" in resp.json()["detail"], resp.text
    anonymous = client.post(path, content=_chunks(2 * 1024 * 1024),
                            headers={"content-type": "application/json", "Authorization": ""})
    assert anonymous.status_code == 413, anonymous.text  # cut off at the limit, before auth reads anything


def test_openapi_documents_the_endpoints(client: TestClient) -> None:
    paths = client.get("/openapi.json").json()["paths"]
    assert {"/route", "/plan", "/answer", "/health"} <= set(paths)


def test_shutdown_is_bounded_when_a_background_task_ignores_cancellation(
    settings, caplog: pytest.LogCaptureFixture,  # type: ignore[no-untyped-def]
) -> None:
    """A background task that swallows its cancellation must not hold the lifespan's shutdown (and so
    the process, or a test session) forever: shutdown goes on after the grace and says which task."""
    import asyncio
    import logging

    from server.api.app import SHUTDOWN_GRACE_S, create_app

    async def stubborn() -> None:  # swallows the lifespan's cancellation, then ends on its own
        try:
            await asyncio.sleep(3600)
        except asyncio.CancelledError:
            await asyncio.sleep(SHUTDOWN_GRACE_S + 3)

    app = create_app(settings)
    with TestClient(app) as test_client:
        test_client.portal.call(lambda: app.state.background.add(asyncio.create_task(stubborn(), name="stubborn")))
        caplog.set_level(logging.WARNING, logger="uspilot.http")
    warned = [r.getMessage() for r in caplog.records if "still running" in r.getMessage()]
    assert warned and "stubborn" in warned[0]


@pytest.mark.parametrize(("path", "body", "says"), [
    ("/route", b'{"text": NaN}', "string"),
    ("/route", b'{"text": Infinity}', "string"),
    ("/route", b'{"text": "scan \\ud800 liver"}', "surrogate"),
    ("/plan", b'{"text": "scan \\udfff my liver please"}', "surrogate"),
    ("/robots/robot-1/control", b'{"action": "increase_force", "delta_n": NaN}', "delta_n"),
    ("/robots/robot-1/control", b'{"action": "decrease_force", "delta_n": -Infinity}', "greater than 0"),
])
def test_values_json_cannot_carry_are_a_422_with_a_reason_not_a_500(
    client: TestClient, path: str, body: bytes, says: str
) -> None:
    """Issue 21, defects 2 and 3: NaN, Infinity and a lone surrogate made the 422 itself fail (500), and a
    lone surrogate passed the text check to fail in the tokenizer."""
    resp = client.post(path, content=body, headers={"content-type": "application/json"})
    assert resp.status_code == 422, resp.text
    assert says in resp.text, resp.text
