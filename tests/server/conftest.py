"""Server fixtures: the real embedded model (loaded once per session) and the real app."""

from __future__ import annotations

from collections.abc import Iterator
from uuid import uuid4

import pytest
from fastapi.testclient import TestClient

from server.api.app import create_app
from server.llm import LLMBackend, get_backend
from server.security.auth import new_token
from server.services import Services, build_services
from server.settings import Settings
from tests.redis_keys import delete_prefix_at

#: Plain tokens of the test app, by role (only their hashes are in the settings, as in production).
OPERATOR_TOKEN, OPERATOR_SPEC = new_token("test-operator", "operator")
VIEWER_TOKEN, VIEWER_SPEC = new_token("test-viewer", "viewer")


def bearer(token: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {token}"}


@pytest.fixture(scope="session")
def settings(redis_url: str) -> Iterator[Settings]:
    # One torch thread: on a loaded 2-core machine two threads collapse generation speed. The app's
    # Redis keys live under a prefix of this session's own, deleted at the end.
    prefix = f"uspilot-test-{uuid4().hex[:8]}"
    yield Settings(redis_url=redis_url, redis_prefix=prefix, llm={"torch_threads": 1}, log_format="text",
                   auth={"tokens": [OPERATOR_SPEC.model_dump(), VIEWER_SPEC.model_dump()]},
                   audit={"outcome_poll_s": 0.5})
    delete_prefix_at(redis_url, prefix)


@pytest.fixture(scope="session")
def llm(settings: Settings) -> LLMBackend:
    return get_backend(settings.llm)


@pytest.fixture(scope="session")
def services(settings: Settings, llm: LLMBackend) -> Services:
    return build_services(settings)


@pytest.fixture(scope="session")
def client(settings: Settings, services: Services) -> Iterator[TestClient]:
    with TestClient(create_app(settings), headers=bearer(OPERATOR_TOKEN)) as test_client:
        yield test_client
