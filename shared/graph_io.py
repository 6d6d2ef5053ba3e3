"""Loading API graphs from disk: our own format, and the GNN4TaskPlan / TaskBench ``graph_desc.json``."""

from __future__ import annotations

import json
import logging
import os
import re
from collections.abc import Callable
from pathlib import Path
from typing import Any

from pydantic import ValidationError

from shared.api_graph import ApiEdge, ApiGraph, ApiSpec
from shared.errors import GraphFormatError, GraphNotFoundError

log = logging.getLogger(__name__)

GRAPHS_DIR_ENV = "USPILOT_GRAPHS_DIR"

# TaskBench parameter types -> JSON-schema fragments; anything not listed is treated as a string.
_PARAM_TYPES: dict[str, dict[str, str]] = {
    "string": {"type": "string"},
    "str": {"type": "string"},
    "number": {"type": "number"},
    "float": {"type": "number"},
    "int": {"type": "integer"},
    "integer": {"type": "integer"},
    "date": {"type": "string", "format": "date"},
}
_GRAPH_NAME_RE = re.compile(r"^[A-Za-z0-9_\-]+$")


def load_graph(path: str | Path, graph_id: str | None = None) -> ApiGraph:
    """Read a graph file of either format; ``graph_id`` overrides the id the file implies."""
    path = Path(path)
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError) as exc:
        raise GraphFormatError(f"cannot read graph file {path}: {exc}") from None
    except json.JSONDecodeError as exc:
        raise GraphFormatError(f"graph file {path} is not valid JSON: {exc}") from None
    if isinstance(data, dict) and "apis" in data:
        if graph_id is not None:
            data = {**data, "graph_id": graph_id}
        return _validated(path, lambda: ApiGraph.model_validate(data))
    if isinstance(data, dict) and isinstance(data.get("nodes"), list) and isinstance(data.get("links"), list):
        return _validated(path, lambda: _from_taskbench(data, graph_id or path.resolve().parent.name))
    raise GraphFormatError(
        f"graph file {path} has an unknown shape: expected an object with 'graph_id', 'apis', 'edges' "
        "(USPilot format) or with 'nodes' and 'links' lists (GNN4TaskPlan graph_desc.json)"
    )


def _validated(path: Path, build: Callable[[], ApiGraph]) -> ApiGraph:
    """Run ``build`` and turn any content error into a GraphFormatError that names the file."""
    try:
        return build()
    except ValidationError as exc:
        details = "; ".join(
            f"{'.'.join(str(p) for p in err['loc']) or '<root>'}: {err['msg']}" for err in exc.errors()[:10]
        )
        raise GraphFormatError(f"graph file {path} is invalid: {details}") from None
    except (KeyError, TypeError, AttributeError, ValueError) as exc:
        raise GraphFormatError(f"graph file {path} is malformed: {exc!r}") from None


def _from_taskbench(data: dict[str, Any], graph_id: str) -> ApiGraph:
    """Convert a foreign graph, repairing what its authors left in: duplicate links and self-loops."""
    apis = [
        ApiSpec(name=node["id"], description=node.get("desc", ""), params=_params_schema(node))
        for node in data["nodes"]
    ]
    edges: list[ApiEdge] = []
    seen: set[tuple[str, str]] = set()
    dropped = 0
    for link in data["links"]:
        pair = (link["source"], link["target"])
        if pair[0] == pair[1] or pair in seen:
            dropped += 1
            continue
        seen.add(pair)
        edges.append(ApiEdge(source=pair[0], target=pair[1]))
    if dropped:
        log.debug("graph %s: dropped %d duplicate or self-loop links", graph_id, dropped)
    return ApiGraph(graph_id=graph_id, apis=apis, edges=edges)


def _params_schema(node: dict[str, Any]) -> dict[str, Any]:
    """TaskBench ``parameters: [{name, type, desc}]`` -> a JSON-schema object; all listed are required."""
    properties: dict[str, Any] = {}
    for param in node.get("parameters") or []:
        fragment = dict(_PARAM_TYPES.get(str(param.get("type", "string")).lower(), {"type": "string"}))
        if param.get("desc"):
            fragment["description"] = param["desc"]
        properties[param["name"]] = fragment
    return {
        "type": "object",
        "properties": properties,
        "required": list(properties),
        "additionalProperties": False,
    }


def shipped_graphs_dir() -> Path:
    """The project's ``graphs/`` folder, or ``$USPILOT_GRAPHS_DIR`` where a deployment keeps graphs."""
    override = os.environ.get(GRAPHS_DIR_ENV)
    if override:
        return Path(override)
    return Path(__file__).resolve().parents[1] / "graphs"


def list_shipped_graphs() -> list[str]:
    """Names accepted by :func:`load_shipped_graph`, sorted."""
    folder = shipped_graphs_dir()
    if not folder.is_dir():
        return []
    return sorted(p.stem for p in folder.glob("*.json") if p.is_file())


def load_shipped_graph(name: str = "ultrasound") -> ApiGraph:
    """Load ``<graphs dir>/<name>.json``; the name is a bare word, never a path."""
    folder = shipped_graphs_dir()
    if not _GRAPH_NAME_RE.fullmatch(name) or not (folder / f"{name}.json").is_file():
        available = ", ".join(list_shipped_graphs()) or "none"
        raise GraphNotFoundError(f"no shipped graph named {name!r} in {folder} (available: {available})")
    return load_graph(folder / f"{name}.json")
