"""The robot PC installs without the server's stack: its requirements agree with pyproject.toml, and
nothing under robot_agent (the CLI commands it contributes included) imports torch or the server."""

from __future__ import annotations

import subprocess
import sys
import tomllib
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]


def _name(spec: str) -> str:
    for sep in "<>=!~[ ":
        spec = spec.split(sep)[0]
    return spec.strip().lower()


def test_agent_requirements_use_the_project_specs_and_leave_torch_out() -> None:
    project = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["dependencies"]
    declared = {_name(s): s.replace(" ", "") for s in project}
    lines = [ln.strip() for ln in (REPO / "deployments/agent-requirements.txt").read_text().splitlines()]
    wanted = [ln for ln in lines if ln and not ln.startswith("#")]
    assert wanted, "no requirements listed"
    for spec in wanted:
        assert _name(spec) in declared, f"{spec} is not a dependency in pyproject.toml"
        assert declared[_name(spec)] == spec.replace(" ", ""), f"{spec} differs from pyproject's {declared[_name(spec)]}"
    names = {_name(s) for s in wanted}
    assert not names & {"torch", "transformers", "accelerate", "torch-geometric", "fastapi"}


def test_the_whole_robot_agent_imports_without_torch_or_the_server() -> None:
    code = (
        "import pkgutil, sys, importlib, robot_agent\n"
        "for m in pkgutil.walk_packages(robot_agent.__path__, 'robot_agent.'):\n"
        "    if not m.name.endswith('__main__'):\n"
        "        importlib.import_module(m.name)\n"
        "bad = sorted({m.split('.')[0] for m in sys.modules} & {'server', 'torch', 'transformers'})\n"
        "print(bad); sys.exit(1 if bad else 0)\n"
    )
    proc = subprocess.run([sys.executable, "-c", code], check=False, cwd=REPO, capture_output=True, text=True, timeout=120,
                          env={"MUJOCO_GL": "egl", "PATH": "/usr/bin:/bin"})
    assert proc.returncode == 0, proc.stdout + proc.stderr


def test_the_uspilot_command_loads_without_torch_so_the_agent_image_can_run_it() -> None:
    code = ("import sys, server.cli\n"
            "bad = sorted({m.split('.')[0] for m in sys.modules} & {'torch', 'transformers', 'fastapi', 'mujoco'})\n"
            "print(bad); sys.exit(1 if bad else 0)\n")
    proc = subprocess.run([sys.executable, "-c", code], check=False, cwd=REPO, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stdout + proc.stderr
