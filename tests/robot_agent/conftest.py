"""Fixtures of the robot-agent tests: one simulated cell per test module (a cell takes seconds to build)."""

from __future__ import annotations

from collections.abc import Iterator

import pytest

from robot_agent.runner import SimRunner
from robot_agent.settings import AgentSettings


@pytest.fixture(scope="module")
def sim_runner(tmp_path_factory: pytest.TempPathFactory) -> Iterator[SimRunner]:
    base = AgentSettings()
    settings = base.model_copy(update={"exam": base.exam.model_copy(
        update={"output_dir": tmp_path_factory.mktemp("exams")})})
    runner = SimRunner(settings)
    yield runner
    runner.close()
