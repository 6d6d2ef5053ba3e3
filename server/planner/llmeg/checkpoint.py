"""What a trained LLMEG model carries, so that serving rebuilds exactly what was trained and measured."""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from server.planner.llmeg.model import LLMEG, LLMEGConfig
from shared.api_graph import ApiGraph

FORMAT = "uspilot-llmeg"
FORMAT_VERSION = 1


class CheckpointError(ValueError):
    """A planner checkpoint that cannot be used; the message says why."""


def graph_fingerprint(graph: ApiGraph) -> str:
    """Names, descriptions and edges: what the vertex features and the adjacency are built from."""
    payload = json.dumps({"apis": [[a.name, a.description] for a in graph.apis],
                          "edges": [[e.source, e.target] for e in graph.edges]}, sort_keys=True)
    return hashlib.sha256(payload.encode()).hexdigest()[:16]


@dataclass
class PlannerCheckpoint:
    """Weights plus the settings inference must repeat: the feature source, the masking of subtasks
    the model was trained on, and the decision threshold calibrated on validation data."""

    config: LLMEGConfig
    state_dict: dict[str, torch.Tensor]
    features: str
    feature_name: str
    threshold: float
    graph_id: str
    graph_sha: str
    masked_steps: bool = True
    metrics: dict[str, Any] = field(default_factory=dict)

    def build(self) -> LLMEG:
        model = LLMEG(self.config)
        model.load_state_dict(self.state_dict)
        return model.eval()

    def check_graph(self, graph: ApiGraph) -> None:
        """Refuse a graph other than the one trained on (features and adjacency would not match)."""
        if graph_fingerprint(graph) != self.graph_sha:
            raise CheckpointError(
                f"planner checkpoint was trained on graph {self.graph_id!r} (fingerprint {self.graph_sha}); "
                f"graph {graph.graph_id!r} differs ({graph_fingerprint(graph)}): retrain with "
                "`uspilot train planner`")

    def save(self, path: Path) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(".tmp")
        torch.save({"format": FORMAT, "version": FORMAT_VERSION, "config": self.config.to_dict(),
                    "state_dict": self.state_dict, "features": self.features, "feature_name": self.feature_name,
                    "threshold": self.threshold, "graph_id": self.graph_id, "graph_sha": self.graph_sha,
                    "masked_steps": self.masked_steps, "metrics": self.metrics}, tmp)
        tmp.replace(path)

    @classmethod
    def load(cls, path: Path) -> PlannerCheckpoint:
        try:
            raw = torch.load(path, map_location="cpu", weights_only=True)
        except FileNotFoundError:
            raise CheckpointError(f"planner checkpoint {path} does not exist") from None
        except Exception as exc:  # noqa: BLE001 - any unreadable file gets the same clear error
            raise CheckpointError(f"planner checkpoint {path} cannot be read: {exc}") from None
        if not isinstance(raw, dict) or raw.get("format") != FORMAT or raw.get("version") != FORMAT_VERSION:
            raise CheckpointError(f"{path} is not a {FORMAT} v{FORMAT_VERSION} checkpoint")
        return cls(config=LLMEGConfig(**raw["config"]), state_dict=raw["state_dict"], features=raw["features"],
                   feature_name=raw["feature_name"], threshold=float(raw["threshold"]), graph_id=raw["graph_id"],
                   graph_sha=raw["graph_sha"], masked_steps=bool(raw["masked_steps"]), metrics=raw["metrics"])
