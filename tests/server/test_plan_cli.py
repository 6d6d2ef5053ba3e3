"""``uspilot bench plan`` and ``uspilot train planner`` as real subprocesses, on a TaskBench-format folder."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import torch

from server.planner.llmeg.checkpoint import PlannerCheckpoint
from tests.server.taskbench_fixture import write_taskbench_folder
from tests.server.test_cli import ENV

ENV_LOCAL = dict(ENV)


def uspilot(*args: str, cache: Path) -> subprocess.CompletedProcess[str]:
    """The CLI with its feature cache in the test's own folder (never the user's)."""
    env = {**ENV_LOCAL, "USPILOT_LLM__CACHE_DIR": str(cache)}
    return subprocess.run([sys.executable, "-m", "server.cli", *args], capture_output=True, text=True, env=env,
                          timeout=600, check=False)

METRIC_KEYS = {"node_f1", "link_f1", "accuracy", "node_hallucination", "link_hallucination", "ms_per_sample"}


def test_bench_plan_on_a_taskbench_folder_prints_the_contract(tmp_path: Path) -> None:
    folder = write_taskbench_folder(tmp_path / "tb", n=120)
    proc = uspilot("bench", "plan", "--dataset", str(folder), "--steps", "oracle_masked", "--methods",
                   "string_match,gnn4taskplan,llmeg_dfs,llmeg_aligned", "--epochs", "40", "--json", cache=tmp_path)
    assert proc.returncode == 0, proc.stderr
    report = json.loads(proc.stdout)
    assert report["dataset"] == "tb" and report["steps"] == "oracle_masked" and report["n_test"] == 30
    assert set(report["methods"]) == {"string_match", "gnn4taskplan", "llmeg_dfs", "llmeg_aligned"}
    for block in report["methods"].values():
        assert METRIC_KEYS <= set(block)
        assert block["node_hallucination"] == 0.0 and block["link_hallucination"] == 0.0
    # Masked steps hide the tool names, so string matching finds nothing; the trained model still does.
    assert report["methods"]["string_match"]["node_f1"] == 0.0
    assert report["methods"]["llmeg_aligned"]["node_f1"] > 0.5
    oracle = uspilot("bench", "plan", "--dataset", str(folder), "--steps", "oracle", "--methods", "string_match",
                     "--json", cache=tmp_path)
    assert json.loads(oracle.stdout)["methods"]["string_match"]["accuracy"] == 1.0


def test_bench_plan_rejects_bad_arguments(tmp_path: Path) -> None:
    folder = write_taskbench_folder(tmp_path / "tb", n=10)
    bad_method = uspilot("bench", "plan", "--dataset", str(folder), "--methods", "oracle_cheat", "--json", cache=tmp_path)
    assert bad_method.returncode == 2 and "unknown method" in bad_method.stderr and "Traceback" not in bad_method.stderr
    bad_steps = uspilot("bench", "plan", "--dataset", str(folder), "--steps", "magic", cache=tmp_path)
    assert bad_steps.returncode == 2 and "--steps" in bad_steps.stderr
    missing = uspilot("bench", "plan", "--dataset", str(tmp_path / "nowhere"), cache=tmp_path)
    assert missing.returncode == 2 and "not found" in missing.stderr


def test_train_planner_writes_checkpoint_and_metrics(tmp_path: Path) -> None:
    folder = write_taskbench_folder(tmp_path / "tb", n=80)
    out = tmp_path / "tb.pt"
    proc = uspilot("train", "planner", "--graph", str(folder / "graph_desc.json"), "--data", str(folder),
                   "--out", str(out), "--epochs", "10", cache=tmp_path)
    assert proc.returncode == 0, proc.stderr
    metrics = json.loads(proc.stdout)
    # The synthetic requests are easy: the zero-shot text prior alone may already solve them.
    assert metrics["test_accuracy"] >= max(0.9, metrics["untrained_test_accuracy"])
    saved = json.loads(out.with_suffix(".metrics.json").read_text())
    assert saved["history"] and saved["test_accuracy"] == metrics["test_accuracy"]
    checkpoint = PlannerCheckpoint.load(out)
    assert checkpoint.graph_id == "tb" and all(torch.isfinite(v).all() for v in checkpoint.state_dict.values())


def test_train_planner_rejects_a_bad_graph(tmp_path: Path) -> None:
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"nodes": [{"id": "A", "desc": "a"}], "links": [{"source": "A", "target": "B"}]}))
    proc = uspilot("train", "planner", "--graph", str(bad), cache=tmp_path)
    assert proc.returncode == 2 and "B" in proc.stderr and "Traceback" not in proc.stderr
    unknown = uspilot("train", "planner", "--graph", "no_such_graph", cache=tmp_path)
    assert unknown.returncode == 2 and "no shipped graph" in unknown.stderr
