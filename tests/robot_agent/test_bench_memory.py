"""``uspilot bench agent-memory``: the figures come from real scans on the sim cell, the slope is a fit."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from robot_agent.bench_memory import growth_per_scan, run_memory_bench
from robot_agent.protocols import full_exam
from shared.graph_io import load_shipped_graph

REPO = Path(__file__).resolve().parents[2]


def test_growth_per_scan_is_the_least_squares_slope_after_warm_up() -> None:
    assert growth_per_scan([300.0, 310.0, 320.0, 321.0, 322.0, 323.0], warmup=2) == pytest.approx(1.0)
    assert growth_per_scan([300.0, 350.0, 350.0, 350.0], warmup=1) == pytest.approx(0.0)
    assert growth_per_scan([300.0, 301.0], warmup=1) is None  # one scan after warm-up: no slope


def test_a_short_run_from_the_cli_scans_completely_and_reports_every_api() -> None:
    """Run as an operator would, in a fresh process with no ``MUJOCO_GL`` set: the sim must choose its
    offscreen GL itself, whatever robot_agent module is imported first."""
    env = {k: v for k, v in os.environ.items() if k != "MUJOCO_GL"}
    done = subprocess.run([sys.executable, "-m", "server.cli", "bench", "agent-memory", "--scans", "3", "--warmup",
                           "1", "--max-mb-per-scan", "1000", "--json"], cwd=REPO, env=env, capture_output=True,
                          text=True, timeout=600, check=False)
    assert done.returncode == 0, done.stderr[-3000:]
    report = json.loads(done.stdout)
    assert report["within_bound"] is True and report["max_mb_per_scan"] == 1000
    assert report["steps_not_completed"] == []
    assert len(report["rss_mb_after_each_scan"]) == 3 and all(v > 100 for v in report["rss_mb_after_each_scan"])
    assert report["frames"] > 0 and report["growth_mb_per_scan"] is not None
    exam_apis = {c.api for c in full_exam("thyroid", load_shipped_graph()).steps} | {"return_home"}
    assert set(report["per_api_mb_per_scan"]) == exam_apis


def test_too_few_scans_for_a_slope_are_refused_before_anything_runs() -> None:
    with pytest.raises(ValueError, match="at least warmup"):
        run_memory_bench("thyroid", scans=2, warmup=1)
