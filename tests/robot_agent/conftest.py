"""Fixtures of the robot-agent tests: one simulated cell per test module (a cell takes seconds to build)."""

from __future__ import annotations

import warnings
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


@pytest.fixture(autouse=True)
def _untripped_sim_runner(request: pytest.FixtureRequest) -> Iterator[None]:
    """The module's cell is shared: a test that leaves its limiter tripped is named (a warning with the
    trip), and the trip cleared, so that it fails alone instead of every later test of the module."""
    runner = request.getfixturevalue("sim_runner") if "sim_runner" in request.fixturenames else None
    yield
    trip = None if runner is None else runner.protective_stop
    if runner is not None and trip is not None:
        warnings.warn(f"{request.node.nodeid} left the shared cell's limiter tripped ({trip}); reset",
                      stacklevel=1)
        runner.reset_protective_stop()
