"""Filling an API's arguments for one subtask, shared by every planner.

Enumerated values are chosen by likelihood (the chooser can only return a listed value), defaults fill
the rest, and a required number without a default gets the middle of its range, which the schema
admits. Every planner's output is validated against the graph afterwards in any case.
"""

from __future__ import annotations

from typing import Any

from server.planner.selection import Chooser
from shared.api_graph import ApiGraph


def fill_args(chooser: Chooser, graph: ApiGraph, request: str, subtask: str, api: str) -> dict[str, Any]:
    schema = graph.spec(api).params
    required = set(schema.get("required", []))
    args: dict[str, Any] = {}
    for name, prop in schema.get("properties", {}).items():
        if "enum" in prop:
            args[name] = chooser.choose_value(request, subtask, api, name, prop["enum"])
        elif "default" in prop:
            args[name] = prop["default"]
        elif name in required and "minimum" in prop and "maximum" in prop:
            mid = (prop["minimum"] + prop["maximum"]) / 2
            args[name] = int(mid) if prop.get("type") == "integer" else mid
    return args
