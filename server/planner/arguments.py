"""Filling an API's arguments for one subtask, shared by every planner.

Enumerated values are chosen by likelihood (the chooser can only return a listed value), defaults fill
the rest, and a required number without a default gets the middle of its range, which the schema
admits. Every planner's output is validated against the graph afterwards in any case.
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from typing import Any

from server.planner.selection import Chooser, spoken
from shared.api_graph import ApiGraph


def verbatim_value(subtask: str, values: Sequence[Any]) -> Any | None:
    """The one enum value the subtask names word for word, or None (then the LLM chooses).

    The subtask is what the likelihood chooser reads too, so when it spells exactly one value
    ("… to curvilinear probe", "… to endocrinology department") that value is the choice, at no model
    cost. A value whose words sit inside another value ("supine" in "supine neck extended") is never
    taken this way, and neither is a subtask that names two values.
    """
    words = {v: spoken(v).strip().lower() for v in values}
    named = [v for v, w in words.items() if re.search(rf"\b{re.escape(w)}\b", subtask.lower())]
    if len(named) != 1:
        return None
    only = words[named[0]]
    if any(only != w and re.search(rf"\b{re.escape(only)}\b", w) for w in words.values()):
        return None
    return named[0]


def fill_args(chooser: Chooser, graph: ApiGraph, request: str, subtask: str, api: str,
              carried: dict[str, Any] | None = None) -> dict[str, Any]:
    """Arguments for ``api`` from its subtask, in this order for an enumerated one: the value the
    subtask names verbatim; else the value an earlier step of the same plan chose for a parameter of
    the same name (``carried``, updated here), since one examination is of one organ: a vague
    "Segment the area" after "detect the gallbladder" means the gallbladder; else the likelihood choice.
    """
    schema = graph.spec(api).params
    required = set(schema.get("required", []))
    args: dict[str, Any] = {}
    for name, prop in schema.get("properties", {}).items():
        if "enum" in prop:
            value = verbatim_value(subtask, prop["enum"])
            if value is None and carried is not None and carried.get(name) in prop["enum"]:
                value = carried[name]
            if value is None:
                value = chooser.choose_value(request, subtask, api, name, prop["enum"])
            args[name] = value
            if carried is not None:
                carried[name] = value
        elif "default" in prop:
            args[name] = prop["default"]
        elif name in required and "minimum" in prop and "maximum" in prop:
            mid = (prop["minimum"] + prop["maximum"]) / 2
            args[name] = int(mid) if prop.get("type") == "integer" else mid
    return args
