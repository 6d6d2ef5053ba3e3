"""Fuzzing the OpenAPI schema with schemathesis: whatever a client sends, the answer is never a 5xx
crash. The app is the real one (real model, real Redis) with small generation budgets so that
examples stay cheap; examples per operation are bounded.

Schemathesis generates the cases from the app's own OpenAPI document; they are sent through a
`TestClient`, which owns the app's lifespan (start-up and an orderly shutdown), rather than through
schemathesis' ASGI transport, whose process-wide lifespans hung on shutdown in the full suite.

One 5xx is an answer, not a crash: 503 with a reason (a robot that is offline, Redis unavailable, a full
model queue) is how the service refuses work it cannot do safely, so the check allows exactly that.
"""

from __future__ import annotations

from typing import Any

import pytest
import schemathesis

# Imported now, at collection, not lazily inside the test: imported deep in a test's stack (about 258
# frames under pytest and hypothesis), CPython 3.11.7's AST validator raised "SystemError: AST constructor
# recursion depth mismatch" while pytest rewrote this plugin's modules (seen once in the full suite).
import schemathesis.specs.openapi.schemas
from fastapi.testclient import TestClient
from hypothesis import HealthCheck, given
from hypothesis import settings as hyp_settings

from server.api.app import create_app
from server.settings import Settings
from tests.server.conftest import OPERATOR_TOKEN, bearer

pytestmark = pytest.mark.model

EXAMPLES_PER_OPERATION = 15
REFUSALS_503 = ("offline", "unavailable", "queue holds")
BASE = "http://testserver"


@schemathesis.serializer("audio/wav")
def _wav_bytes(_ctx: Any, value: Any) -> bytes:
    """POST /voice/transcribe takes a recording: generated bodies go out as raw bytes (mostly not WAV,
    which is the point: they must get a 4xx, never a 5xx)."""
    return value if isinstance(value, bytes) else str(value).encode()


def _send(client: TestClient, case: schemathesis.Case) -> Any:
    kwargs = case.as_transport_kwargs(base_url=BASE)
    body: dict[str, Any] = {}
    if "json" in kwargs:
        body["json"] = kwargs["json"]
    elif kwargs.get("data") is not None:
        body["content"] = kwargs["data"]
    headers = {**{k: str(v) for k, v in (kwargs.get("headers") or {}).items()}, **bearer(OPERATOR_TOKEN)}
    return client.request(kwargs["method"], kwargs["url"].removeprefix(BASE), params=kwargs.get("params"),
                          headers=headers, **body)


def test_no_input_crashes_the_server(settings: Settings, services) -> None:  # type: ignore[no-untyped-def]
    small = settings.model_copy(update={
        "answer": settings.answer.model_copy(update={"answer_tokens": 8}),
        "planner": settings.planner.model_copy(update={"subtask_tokens": 24}),
    })
    app = create_app(small)
    schema = schemathesis.openapi.from_dict(app.openapi())
    operations = [result.ok() for result in schema.get_all_operations()]
    assert len(operations) >= 10
    calls: dict[str, int] = {}
    with TestClient(app) as client:

        def check(case: schemathesis.Case) -> None:
            calls[case.operation.label] = calls.get(case.operation.label, 0) + 1
            response = _send(client, case)
            where = f"{case.method} {case.formatted_path}: {case.as_curl_command()}"
            if response.status_code == 503:
                detail = response.json().get("detail", "")
                assert any(r in detail for r in REFUSALS_503), (where, detail)
            else:
                assert response.status_code < 500, (where, response.status_code, response.text[:500])
            if 400 <= response.status_code < 500:
                assert response.json().get("detail"), f"a 4xx must say why: {where}"

        for operation in operations:
            run = hyp_settings(max_examples=EXAMPLES_PER_OPERATION, deadline=None, database=None,
                               suppress_health_check=list(HealthCheck))(given(case=operation.as_strategy())(check))
            run()
    assert len(calls) == len(operations) and sum(calls.values()) >= 5 * len(operations), calls
