"""The robot PC's commands as a user runs them: ``uspilot sim scan`` and friends, in a subprocess."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]


def _uspilot(*args: str, timeout: float = 600) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "MUJOCO_GL": "egl"}
    return subprocess.run([sys.executable, "-m", "server.cli", *args], check=False, cwd=REPO, env=env, capture_output=True,
                          text=True, timeout=timeout)


def test_sim_scan_writes_a_force_plot_frames_and_a_report(tmp_path: Path) -> None:
    done = _uspilot("sim", "scan", "--organ", "thyroid", "--out", str(tmp_path))
    assert done.returncode == 0, done.stderr[-2000:]
    summary = json.loads(done.stdout)
    assert summary["status"] == "completed"
    assert [s["api"] for s in summary["steps"]][-1] == "return_home"
    plot = Path(summary["force_plot"])
    assert plot.is_file() and plot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert summary["frames"] and all(Path(f).is_file() for f in summary["frames"])
    assert list(Path(summary["folder"]).glob("report-*.json"))
    assert summary["scan_force_rmse_n"] is not None and summary["scan_force_rmse_n"] < 0.5


@pytest.mark.parametrize(("args", "message"), [
    (("sim", "scan", "--organ", "heart"), "unknown organ"),
    (("bench", "control", "--organs", "liver", "--setpoints", "five"), "--setpoints must be numbers"),
    (("agent", "--robot-id", "bad:id"), "robot_id"),
    (("bench", "agent-memory", "--organ", "heart"), "unknown organ"),
    (("bench", "agent-memory", "--scans", "4", "--warmup", "3"), "--scans must be at least --warmup + 2"),
])
def test_bad_input_gets_a_message_and_exit_2_without_a_traceback(args: tuple[str, ...], message: str) -> None:
    done = _uspilot(*args, timeout=120)
    assert done.returncode == 2
    assert message in done.stderr and "Traceback" not in done.stderr
