"""API specs and the directed graph of which API may follow which: the planner's whole world."""

from __future__ import annotations

import copy
import re
from collections import deque
from typing import Any

from jsonschema import Draft202012Validator
from jsonschema.exceptions import SchemaError
from pydantic import BaseModel, ConfigDict, Field, PrivateAttr, field_validator, model_validator

from shared.errors import UnknownApiError

# Identifier-like, so a name survives prompts, logs and stream entries unchanged; spaces, dots, dashes and
# parentheses are allowed because the TaskBench graphs use names such as "Image Search (by Image)".
_NAME_RE = re.compile(r"^[A-Za-z_][A-Za-z0-9_.()\- ]{0,127}$")


def _empty_object_schema() -> dict[str, Any]:
    return {"type": "object", "properties": {}, "required": [], "additionalProperties": False}


def _check_api_name(name: str) -> str:
    """Reject names that would not survive a prompt or a log line intact."""
    if not _NAME_RE.fullmatch(name) or name != name.strip():
        raise ValueError(
            f"invalid API name {name!r}: use letters, digits, '_', '.', '-', '(', ')' or inner spaces, "
            "starting with a letter or '_', at most 128 characters"
        )
    return name


class ApiSpec(BaseModel):
    """One API: its name, what it does (the planner reads this), and a JSON schema for its arguments."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    name: str
    description: str
    params: dict[str, Any] = Field(default_factory=_empty_object_schema)
    #: Regular expressions (case-insensitive) for wordings that ask for this API by name ("with Doppler",
    #: "park the arm"). The planner keeps an API a request names this way (server/planner/mentions.py);
    #: they are not part of the vertex features, so adding one needs no retraining.
    mentions: tuple[str, ...] = ()

    @field_validator("name")
    @classmethod
    def _check_name(cls, name: str) -> str:
        return _check_api_name(name)

    @field_validator("mentions")
    @classmethod
    def _check_mentions(cls, mentions: tuple[str, ...]) -> tuple[str, ...]:
        for pattern in mentions:
            try:
                re.compile(pattern)
            except re.error as exc:
                raise ValueError(f"mention {pattern!r} is not a valid regular expression: {exc}") from None
        return mentions

    @field_validator("params")
    @classmethod
    def _check_params(cls, params: dict[str, Any]) -> dict[str, Any]:
        # A broken schema would make every later argument check meaningless, so fail at load time instead.
        try:
            Draft202012Validator.check_schema(params)
        except SchemaError as exc:
            raise ValueError(f"params is not a valid JSON schema: {exc.message}") from None
        if params.get("type") != "object":
            raise ValueError('params must be an object schema ({"type": "object", ...}): args are a dict')
        return params


class ApiEdge(BaseModel):
    """A directed dependency: ``target`` may directly follow ``source`` in a plan."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    source: str
    target: str


class ApiCall(BaseModel):
    """One step of a plan: which API, with which arguments."""

    model_config = ConfigDict(extra="forbid")

    api: str
    args: dict[str, Any] = Field(default_factory=dict)


class ApiGraph(BaseModel):
    """The APIs a robot (or benchmark) offers and the edges between them.

    Structural errors are rejected at construction; lookups use private indices built once, because the
    planner and the plan validator query the graph on every request.
    """

    model_config = ConfigDict(frozen=True, extra="forbid")

    graph_id: str = Field(min_length=1)
    description: str = ""
    apis: list[ApiSpec]
    edges: list[ApiEdge] = Field(default_factory=list)

    _by_name: dict[str, ApiSpec] = PrivateAttr(default_factory=dict)
    _succ: dict[str, list[str]] = PrivateAttr(default_factory=dict)
    _pred: dict[str, list[str]] = PrivateAttr(default_factory=dict)
    _edge_set: set[tuple[str, str]] = PrivateAttr(default_factory=set)
    _validators: dict[str, Draft202012Validator] = PrivateAttr(default_factory=dict)

    @model_validator(mode="after")
    def _check_structure(self) -> ApiGraph:
        problems: list[str] = []
        seen: set[str] = set()
        for api in self.apis:
            if api.name in seen:
                problems.append(f"duplicate API name {api.name!r}")
            seen.add(api.name)
        seen_edges: set[tuple[str, str]] = set()
        for edge in self.edges:
            pair = (edge.source, edge.target)
            unknown = [n for n in pair if n not in seen]
            if unknown:
                problems.append(f"edge {edge.source!r} -> {edge.target!r} names unknown API(s) {unknown}")
            if edge.source == edge.target:
                problems.append(f"self-loop on {edge.source!r}")
            if pair in seen_edges:
                problems.append(f"duplicate edge {edge.source!r} -> {edge.target!r}")
            seen_edges.add(pair)
        if problems:
            shown = "; ".join(problems[:10])
            more = f" (and {len(problems) - 10} more)" if len(problems) > 10 else ""
            raise ValueError(f"graph {self.graph_id!r} is invalid: {shown}{more}")
        return self

    def model_post_init(self, context: Any, /) -> None:
        self._by_name = {api.name: api for api in self.apis}
        self._succ = {api.name: [] for api in self.apis}
        self._pred = {api.name: [] for api in self.apis}
        for edge in self.edges:
            self._succ.setdefault(edge.source, []).append(edge.target)
            self._pred.setdefault(edge.target, []).append(edge.source)
        self._edge_set = {(e.source, e.target) for e in self.edges}
        self._validators = {}

    def names(self) -> list[str]:
        """API names in file order (the order prompts and embeddings use)."""
        return [api.name for api in self.apis]

    def has_api(self, name: str) -> bool:
        return name in self._by_name

    def spec(self, name: str) -> ApiSpec:
        try:
            return self._by_name[name]
        except KeyError:
            raise UnknownApiError(f"graph {self.graph_id!r} has no API named {name!r}") from None

    def has_edge(self, source: str, target: str) -> bool:
        return (source, target) in self._edge_set

    def successors(self, name: str) -> list[str]:
        """APIs that may directly follow ``name`` (a copy: the index stays untouched)."""
        self.spec(name)
        return list(self._succ[name])

    def predecessors(self, name: str) -> list[str]:
        """APIs that ``name`` may directly follow."""
        self.spec(name)
        return list(self._pred[name])

    def enum(self, name: str, param: str) -> list[Any] | None:
        """The allowed values of ``name``'s parameter ``param``, or None when it has no enum (or no such
        parameter)."""
        return self.spec(name).params.get("properties", {}).get(param, {}).get("enum")

    def path_between(self, source: str, target: str) -> list[str] | None:
        """The APIs strictly between ``source`` and ``target`` on a shortest directed path (``[]`` for an
        edge), or None when no path joins them: what the graph requires in between."""
        self.spec(target)
        previous: dict[str, str | None] = {source: None}
        queue = deque([source])
        while queue and target not in previous:
            node = queue.popleft()
            for nxt in self.successors(node):
                if nxt not in previous:
                    previous[nxt] = node
                    queue.append(nxt)
        if target not in previous:
            return None
        path, node = [], previous[target]
        while node is not None and node != source:
            path.append(node)
            node = previous[node]
        return path[::-1]

    def adjacency(self) -> dict[str, list[str]]:
        """Every API mapped to its successors, APIs without successors included."""
        return {name: list(targets) for name, targets in self._succ.items()}

    def defaults(self, name: str) -> dict[str, Any]:
        """The ``default`` of each parameter that declares one (copies, so callers may mutate them)."""
        props = self.spec(name).params.get("properties", {})
        return {key: copy.deepcopy(p["default"]) for key, p in props.items() if "default" in p}

    def validate_args(self, name: str, args: Any) -> list[str]:
        """Messages for every way ``args`` break the API's schema; empty when they are valid."""
        validator = self._validators.get(name)
        if validator is None:
            validator = Draft202012Validator(
                self.spec(name).params, format_checker=Draft202012Validator.FORMAT_CHECKER
            )
            self._validators[name] = validator
        errors = sorted(
            validator.iter_errors(args), key=lambda e: ([str(p) for p in e.absolute_path], e.message)
        )
        return [
            f"{'/'.join(str(p) for p in e.absolute_path)}: {e.message}" if e.absolute_path else e.message
            for e in errors
        ]
