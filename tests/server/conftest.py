"""Server fixtures: the real embedded model (loaded once per session) and the real app."""

from __future__ import annotations

from collections.abc import Iterator

import pytest
from fastapi.testclient import TestClient

from server.api.app import create_app
from server.llm import LLMBackend, get_backend
from server.services import Services, build_services
from server.settings import Settings


@pytest.fixture(scope="session")
def settings(redis_url: str) -> Settings:
    # One torch thread: on a loaded 2-core machine two threads collapse generation speed.
    return Settings(redis_url=redis_url, llm={"torch_threads": 1})


@pytest.fixture(scope="session")
def llm(settings: Settings) -> LLMBackend:
    return get_backend(settings.llm)


@pytest.fixture(scope="session")
def services(settings: Settings, llm: LLMBackend) -> Services:
    return build_services(settings)


@pytest.fixture(scope="session")
def client(settings: Settings, services: Services) -> Iterator[TestClient]:
    with TestClient(create_app(settings)) as test_client:
        yield test_client
