"""``uspilot train planner``: LLMEG on a graph and a planning dataset, with a checkpoint and metrics file.

The trained model is compared with the same network untrained (same seed) on the test split, so the
metrics file shows what training bought. Features come from a frozen encoder and are cached, so a
second run on the same data starts training at once.
"""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

from server.planner.llmeg.checkpoint import PlannerCheckpoint
from server.planner.llmeg.features import FeatureSource, build_features
from server.planner.llmeg.model import LLMEG
from server.planner.llmeg.selector import GraphSelector
from server.planner.llmeg.training import TrainConfig, encode_samples, seed_everything, set_accuracy, train_llmeg
from server.planner.samples import PlanDataset, PlanSample
from shared.api_graph import ApiGraph

#: The checkpoint /plan loads by default, trained on graphs/ultrasound.json and the Instruction Set.
SHIPPED = Path(__file__).resolve().parents[1] / "planner" / "llmeg" / "weights" / "ultrasound_llmeg.pt"


def selection_accuracy(checkpoint: PlannerCheckpoint, graph: ApiGraph, samples: list[PlanSample], features,
                  model: LLMEG | None = None) -> float:
    """Selection accuracy (exact tool set) on ``samples`` at the checkpoint's threshold."""
    if not samples:
        return 0.0
    selector = GraphSelector(model or checkpoint.build(), graph, features, checkpoint.threshold)
    data = encode_samples(features, graph, samples, checkpoint.masked_steps)
    return round(set_accuracy(data, selector.probs_from_inputs(data.steps), checkpoint.threshold), 4)


def train_planner(graph: ApiGraph, dataset: PlanDataset, *, out: Path, cfg: TrainConfig | None = None,
                  features_source: FeatureSource = "minilm", llm=None, cache_dir: Path | None = None,
                  progress: bool = True) -> PlannerCheckpoint:
    missing = sorted({n for s in dataset.samples.values() for n in s.nodes if not graph.has_api(n)})
    if missing:
        raise ValueError(f"the dataset uses APIs that graph {graph.graph_id!r} lacks: {missing[:10]}")
    cfg = cfg or TrainConfig()
    features = build_features(features_source, llm, cache_dir)
    train, val, test = dataset.take(dataset.train_ids), dataset.take(dataset.val_ids), dataset.take(dataset.test_ids)
    checkpoint = train_llmeg(graph, train, val, features, features_source, cfg, progress=progress)
    seed_everything(cfg.seed)
    untrained = LLMEG(checkpoint.config).eval()
    checkpoint.metrics.update({
        "dataset": dataset.name, "graph_id": graph.graph_id, "n_test": len(test),
        "test_accuracy": selection_accuracy(checkpoint, graph, test, features),
        "untrained_test_accuracy": selection_accuracy(replace(checkpoint, threshold=0.5), graph, test, features, untrained),
        "groups": {g: selection_accuracy(checkpoint, graph, [s for s in test if s.group == g], features)
                   for g in sorted({s.group for s in test})},
    })
    checkpoint.save(out)
    metrics = {k: v for k, v in checkpoint.metrics.items() if k != "history"}
    out.with_suffix(".metrics.json").write_text(json.dumps({**metrics, "history": checkpoint.metrics["history"]},
                                                           indent=2) + "\n")
    return checkpoint
