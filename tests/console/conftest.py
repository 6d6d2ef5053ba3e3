"""The console's tests share the server tests' fixtures (settings with test tokens, the real app)."""

from tests.server.conftest import client, llm, services, settings  # noqa: F401 - pytest fixtures
