"""Fuzzing the OpenAPI schema with schemathesis: whatever a client sends, the answer is never a 5xx
crash. The app is the real one (real model, real Redis) with small generation budgets so that
examples stay cheap; examples per operation are bounded.

One 5xx is an answer, not a crash: 503 with a reason (a robot that is offline, Redis unavailable, a full
model queue) is how the service refuses work it cannot do safely, so the check allows exactly that.
"""

from __future__ import annotations

import pytest
import schemathesis
from hypothesis import HealthCheck, given
from hypothesis import settings as hyp_settings
from schemathesis.python import asgi

from server.api.app import create_app
from server.settings import Settings
from tests.server.conftest import OPERATOR_TOKEN, bearer

pytestmark = pytest.mark.model

EXAMPLES_PER_OPERATION = 15
REFUSALS_503 = ("offline", "unavailable", "queue holds")


CALLS: dict[str, int] = {}


def _check(case: schemathesis.Case) -> None:
    CALLS[case.operation.label] = CALLS.get(case.operation.label, 0) + 1
    response = case.call(headers=bearer(OPERATOR_TOKEN), timeout=60)
    where = f"{case.method} {case.formatted_path}: {case.as_curl_command()}"
    if response.status_code == 503:
        detail = response.json().get("detail", "")
        assert any(r in detail for r in REFUSALS_503), (where, detail)
    else:
        assert response.status_code < 500, (where, response.status_code, response.text[:500])
    if 400 <= response.status_code < 500:
        assert response.json().get("detail"), f"a 4xx must say why: {where}"


def test_no_input_crashes_the_server(settings: Settings, services) -> None:  # type: ignore[no-untyped-def]
    small = settings.model_copy(update={
        "answer": settings.answer.model_copy(update={"answer_tokens": 8}),
        "planner": settings.planner.model_copy(update={"subtask_tokens": 24}),
    })
    schema = schemathesis.openapi.from_asgi("/openapi.json", create_app(small))
    operations = [result.ok() for result in schema.get_all_operations()]
    try:
        assert len(operations) >= 10
        for operation in operations:
            run = settings_for_fuzz(given(case=operation.as_strategy())(_check))
            run()
        assert len(CALLS) == len(operations) and sum(CALLS.values()) >= 5 * len(operations), CALLS
    finally:
        asgi.shutdown_lifespans()


def settings_for_fuzz(test):  # type: ignore[no-untyped-def]
    return hyp_settings(max_examples=EXAMPLES_PER_OPERATION, deadline=None, database=None,
                        suppress_health_check=list(HealthCheck))(test)
