"""Plans and their validation against a graph.

Invariant: nothing reaches the robot that the graph does not allow. The server (before XADD) and the robot
agent (before it moves) both call :func:`ensure_valid`, so the two ends share one definition of "allowed".
"""

from __future__ import annotations

import math
from datetime import UTC, datetime
from functools import partial
from typing import Literal
from uuid import uuid4

from pydantic import AwareDatetime, BaseModel, ConfigDict, Field, field_validator

from shared.api_graph import ApiCall, ApiGraph
from shared.version import SCHEMA_VERSION, check_schema_version

ViolationKind = Literal[
    "unknown_api", "bad_args", "edge_index", "edge_not_in_graph", "cycle", "graph_mismatch", "empty", "order", "intent"
]


class Plan(BaseModel):
    """What the planner proposes for one request: steps (API calls) and the dependency edges between them."""

    model_config = ConfigDict(extra="forbid")

    schema_version: int = SCHEMA_VERSION
    plan_id: str = Field(default_factory=lambda: uuid4().hex, min_length=1)
    request: str
    graph_id: str
    intent: Literal["robot", "qa"] = "robot"
    subtasks: list[str] = Field(default_factory=list)
    steps: list[ApiCall] = Field(default_factory=list)
    edges: list[tuple[int, int]] = Field(default_factory=list)
    planner: str
    created_at: AwareDatetime = Field(default_factory=partial(datetime.now, UTC))
    #: The plan this one finishes (a replan after an interrupted or failed step): the same exam, so the
    #: agent keeps that exam's force set-point; every other plan is a new exam and starts at the default.
    continues: str | None = None

    _check_version = field_validator("schema_version")(check_schema_version)


class PlanViolation(BaseModel):
    """One reason a plan may not run; ``step`` is the step index it concerns, None for plan-wide problems."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    kind: ViolationKind
    step: int | None = None
    message: str


class PlanValidationError(ValueError):
    """Raised by :func:`ensure_valid`; ``violations`` lists every problem found, not only the first."""

    def __init__(self, violations: list[PlanViolation]) -> None:
        self.violations = list(violations)
        super().__init__("plan rejected: " + "; ".join(v.message for v in self.violations))

    def __reduce__(self) -> tuple[type[PlanValidationError], tuple[list[PlanViolation]]]:
        return (type(self), (self.violations,))


def chain_edges(n: int) -> list[tuple[int, int]]:
    """Edges of a plain sequence of ``n`` steps: [(0, 1), (1, 2), ...]."""
    if n < 0:
        raise ValueError(f"a plan cannot have {n} steps")
    return [(i, i + 1) for i in range(n - 1)]


def validate_plan(plan: Plan, graph: ApiGraph) -> list[PlanViolation]:
    """Every way ``plan`` breaks ``graph``; an empty list means it may be sent to the robot."""
    if plan.graph_id != graph.graph_id:
        # Checking steps against the wrong graph would only add noise.
        return [
            PlanViolation(
                kind="graph_mismatch",
                message=f"plan is for graph {plan.graph_id!r} but was checked against {graph.graph_id!r}",
            )
        ]
    out: list[PlanViolation] = []
    if plan.intent == "robot" and not plan.steps:
        out.append(PlanViolation(kind="empty", message="a robot plan needs at least one step"))
    for i, call in enumerate(plan.steps):
        if not graph.has_api(call.api):
            out.append(
                PlanViolation(
                    kind="unknown_api",
                    step=i,
                    message=f"step {i}: API {call.api!r} is not in graph {graph.graph_id!r}",
                )
            )
            continue
        for err in graph.validate_args(call.api, call.args):
            out.append(PlanViolation(kind="bad_args", step=i, message=f"step {i} ({call.api}): {err}"))
        for name, value in call.args.items():  # every JSON-schema comparison with NaN is false: check here
            if isinstance(value, float) and not math.isfinite(value):
                out.append(PlanViolation(kind="bad_args", step=i,
                                         message=f"step {i} ({call.api}): {name} is {value}; a number must be finite"))
    n = len(plan.steps)
    usable: set[tuple[int, int]] = set()
    for src, dst in plan.edges:
        if not (0 <= src < n and 0 <= dst < n) or src == dst:
            why = "joins a step to itself" if src == dst else f"is out of range for {n} steps"
            out.append(PlanViolation(kind="edge_index", message=f"edge ({src}, {dst}) {why}"))
            continue
        usable.add((src, dst))
        a, b = plan.steps[src].api, plan.steps[dst].api
        if graph.has_api(a) and graph.has_api(b) and not graph.has_edge(a, b):
            out.append(
                PlanViolation(
                    kind="edge_not_in_graph",
                    step=dst,
                    message=f"edge ({src}, {dst}): {b!r} may not directly follow {a!r} in graph "
                    f"{graph.graph_id!r}",
                )
            )
    if plan.intent == "robot":
        out.extend(_order_violations(n, usable))
    cycle = _find_cycle(n, usable)
    if cycle:
        out.append(
            PlanViolation(
                kind="cycle",
                step=cycle[0],
                message="steps form a cycle: " + " -> ".join(str(i) for i in cycle),
            )
        )
    return out


def _order_violations(n: int, edges: set[tuple[int, int]]) -> list[PlanViolation]:
    """The robot runs steps in list order, so every dependency edge must point forward and every step
    after the first must follow some earlier step; otherwise the list order could break the graph even
    though each edge on its own is allowed (e.g. [execute_robot, change_probe] with no edges)."""
    out = [PlanViolation(kind="order", step=dst,
                         message=f"edge ({src}, {dst}) points backwards: steps run in list order")
           for src, dst in sorted(edges) if src > dst]
    joined = {dst for src, dst in edges if src < dst}
    out.extend(PlanViolation(kind="order", step=k,
                             message=f"step {k} follows no earlier step, so the graph does not allow it here")
               for k in range(1, n) if k not in joined)
    return out


def ensure_executable(plan: Plan, graph: ApiGraph) -> Plan:
    """:func:`ensure_valid`, and a robot plan: what the agent itself accepts (a ``qa`` plan answers a
    question; it never goes to a robot), so the server refuses what the agent would refuse."""
    if plan.intent != "robot":
        raise PlanValidationError([PlanViolation(kind="intent", message=f"a {plan.intent!r} plan answers a question "
                                                 "and cannot run on a robot; only robot plans are executed")])
    return ensure_valid(plan, graph)


def ensure_valid(plan: Plan, graph: ApiGraph) -> Plan:
    """Return ``plan`` unchanged, or raise PlanValidationError listing every violation."""
    violations = validate_plan(plan, graph)
    if violations:
        raise PlanValidationError(violations)
    return plan


def _find_cycle(n: int, edges: set[tuple[int, int]]) -> list[int]:
    """One cycle as a closed path of step indices ([a, b, a]), or [] when the edges form a DAG."""
    succ: dict[int, list[int]] = {i: [] for i in range(n)}
    for src, dst in sorted(edges):
        succ[src].append(dst)
    state = [0] * n  # 0 unvisited, 1 on the current path, 2 finished
    for root in range(n):
        if state[root]:
            continue
        path: list[int] = [root]
        iters = [iter(succ[root])]
        state[root] = 1
        while iters:
            nxt = next(iters[-1], None)
            if nxt is None:
                state[path.pop()] = 2
                iters.pop()
            elif state[nxt] == 1:
                return [*path[path.index(nxt) :], nxt]
            elif state[nxt] == 0:
                state[nxt] = 1
                path.append(nxt)
                iters.append(iter(succ[nxt]))
    return []
