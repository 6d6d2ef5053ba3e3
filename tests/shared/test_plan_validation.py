"""Plan validation: the gate that keeps anything the graph does not allow away from the robot."""

from __future__ import annotations

import pickle
from datetime import UTC, datetime

import pytest
from pydantic import ValidationError

from shared import (
    SCHEMA_VERSION,
    ApiCall,
    ApiGraph,
    Plan,
    PlanValidationError,
    chain_edges,
    ensure_valid,
    validate_plan,
)

PAPER_CHAIN = [
    ApiCall(api="change_probe", args={"probe": "curvilinear"}),
    ApiCall(api="detect_organ", args={"organ": "liver"}),
    ApiCall(api="execute_robot"),
    ApiCall(api="segment_organ", args={"organ": "liver"}),
    ApiCall(api="publish_report", args={"department": "hepatology"}),
]


def _plan(steps: list[ApiCall], edges: list[tuple[int, int]] | None = None, **kw) -> Plan:
    return Plan(
        request="Scan my liver and send the report to hepatology.",
        graph_id=kw.pop("graph_id", "ultrasound"),
        steps=steps,
        edges=chain_edges(len(steps)) if edges is None else edges,
        planner="test",
        **kw,
    )


def _kinds(plan: Plan, graph: ApiGraph) -> list[str]:
    return [v.kind for v in validate_plan(plan, graph)]


def test_chain_edges() -> None:
    assert chain_edges(0) == [] and chain_edges(1) == []
    assert chain_edges(4) == [(0, 1), (1, 2), (2, 3)]
    with pytest.raises(ValueError, match="-1 steps"):
        chain_edges(-1)


def test_paper_chain_is_valid(ultrasound_graph: ApiGraph) -> None:
    plan = _plan(PAPER_CHAIN)
    assert validate_plan(plan, ultrasound_graph) == []
    assert ensure_valid(plan, ultrasound_graph) is plan


def test_long_workflow_with_defaults_is_valid(ultrasound_graph: ApiGraph) -> None:
    names = [
        "locate_patient", "position_patient", "change_probe", "apply_gel", "detect_organ",
        "breath_hold", "execute_robot", "segment_organ", "measure_organ", "save_images",
    ]  # fmt: skip
    args = {
        "position_patient": {"position": "supine"},
        "change_probe": {"probe": "curvilinear"},
        "detect_organ": {"organ": "kidney"},
        "segment_organ": {"organ": "kidney"},
        "measure_organ": {"organ": "kidney", "metric": "size"},
    }
    plan = _plan([ApiCall(api=n, args=args.get(n, {})) for n in names])
    assert validate_plan(plan, ultrasound_graph) == []


def test_dag_plan_is_valid(ultrasound_graph: ApiGraph) -> None:
    steps = [
        ApiCall(api="execute_robot"),
        ApiCall(api="segment_organ", args={"organ": "thyroid"}),
        ApiCall(api="freeze_image"),
        ApiCall(api="measure_organ", args={"organ": "thyroid", "metric": "volume"}),
    ]
    plan = _plan(steps, edges=[(0, 1), (0, 2), (1, 3), (2, 3)])
    assert validate_plan(plan, ultrasound_graph) == []


def test_single_step_live_control_is_valid(ultrasound_graph: ApiGraph) -> None:
    plan = _plan([ApiCall(api="increase_force", args={"delta_n": 2})])
    assert validate_plan(plan, ultrasound_graph) == []


def test_unknown_api(ultrasound_graph: ApiGraph) -> None:
    steps = [*PAPER_CHAIN[:2], ApiCall(api="inject_contrast"), *PAPER_CHAIN[3:]]
    violations = validate_plan(_plan(steps), ultrasound_graph)
    assert [(v.kind, v.step) for v in violations] == [("unknown_api", 2)]
    assert "inject_contrast" in violations[0].message


@pytest.mark.parametrize(
    ("call", "fragment"),
    [
        (ApiCall(api="detect_organ", args={"organ": "brain"}), "is not one of"),
        (ApiCall(api="detect_organ", args={}), "required"),
        (ApiCall(api="increase_force", args={"delta_n": 50}), "maximum"),
        (ApiCall(api="execute_robot", args={"speed": 9}), "unexpected"),
    ],
)
def test_bad_args(ultrasound_graph: ApiGraph, call: ApiCall, fragment: str) -> None:
    violations = validate_plan(_plan([call]), ultrasound_graph)
    assert [(v.kind, v.step) for v in violations] == [("bad_args", 0)]
    assert fragment in violations[0].message and call.api in violations[0].message


def test_edge_not_in_graph(ultrasound_graph: ApiGraph) -> None:
    steps = [ApiCall(api="execute_robot"), ApiCall(api="change_probe", args={"probe": "linear"})]
    violations = validate_plan(_plan(steps), ultrasound_graph)
    assert [(v.kind, v.step) for v in violations] == [("edge_not_in_graph", 1)]
    assert "'change_probe' may not directly follow 'execute_robot'" in violations[0].message


def test_skipping_a_required_step_is_an_edge_not_in_graph(ultrasound_graph: ApiGraph) -> None:
    steps = [PAPER_CHAIN[0], PAPER_CHAIN[2]]  # change_probe -> execute_robot without detect_organ
    assert _kinds(_plan(steps), ultrasound_graph) == ["edge_not_in_graph"]


@pytest.mark.parametrize("edge", [(0, 5), (-1, 0), (2, 2)])
def test_edge_index(ultrasound_graph: ApiGraph, edge: tuple[int, int]) -> None:
    plan = _plan(PAPER_CHAIN, edges=[*chain_edges(5), edge])
    assert _kinds(plan, ultrasound_graph) == ["edge_index"]


def test_cycle(ultrasound_graph: ApiGraph) -> None:
    steps = [
        ApiCall(api="detect_organ", args={"organ": "liver"}),
        ApiCall(api="set_imaging", args={"depth_cm": 16}),
        ApiCall(api="execute_robot"),
    ]
    violations = validate_plan(_plan(steps, edges=[(0, 1), (1, 2), (2, 0)]), ultrasound_graph)
    assert sorted(v.kind for v in violations) == ["cycle", "edge_not_in_graph", "order"]
    cycle = next(v for v in violations if v.kind == "cycle")
    assert "0 -> 1 -> 2 -> 0" in cycle.message


def test_cycle_is_found_even_when_every_edge_is_allowed() -> None:
    graph = ApiGraph.model_validate(
        {
            "graph_id": "loop",
            "apis": [{"name": "a", "description": "A."}, {"name": "b", "description": "B."}],
            "edges": [{"source": "a", "target": "b"}, {"source": "b", "target": "a"}],
        }
    )
    plan = _plan([ApiCall(api="a"), ApiCall(api="b")], edges=[(0, 1), (1, 0)], graph_id="loop")
    assert sorted(_kinds(plan, graph)) == ["cycle", "order"]
    assert _kinds(_plan([ApiCall(api="a"), ApiCall(api="b")], graph_id="loop"), graph) == []


def test_list_order_must_respect_the_edges(ultrasound_graph: ApiGraph) -> None:
    """Steps run in list order: a plan without edges, or with a backwards edge, cannot sneak a forbidden
    order past the edge check."""
    steps = [ApiCall(api="execute_robot"), ApiCall(api="change_probe", args={"probe": "linear"})]
    no_edges = validate_plan(_plan(steps, edges=[]), ultrasound_graph)
    assert [(v.kind, v.step) for v in no_edges] == [("order", 1)]
    # change_probe -> detect_organ is a graph edge, but listed backwards it would run detect_organ first.
    backwards = _plan([ApiCall(api="detect_organ", args={"organ": "liver"}),
                       ApiCall(api="change_probe", args={"probe": "curvilinear"})], edges=[(1, 0)])
    assert [(v.kind, v.step) for v in validate_plan(backwards, ultrasound_graph)] == [("order", 0), ("order", 1)]


def test_graph_mismatch(ultrasound_graph: ApiGraph) -> None:
    violations = validate_plan(_plan(PAPER_CHAIN, graph_id="huggingface"), ultrasound_graph)
    assert [(v.kind, v.step) for v in violations] == [("graph_mismatch", None)]
    assert "'huggingface'" in violations[0].message


def test_empty_robot_plan(ultrasound_graph: ApiGraph) -> None:
    assert _kinds(_plan([]), ultrasound_graph) == ["empty"]


def test_empty_qa_plan_is_valid(ultrasound_graph: ApiGraph) -> None:
    assert validate_plan(_plan([], intent="qa"), ultrasound_graph) == []


def test_every_violation_is_reported(ultrasound_graph: ApiGraph) -> None:
    steps = [
        ApiCall(api="fly"),
        ApiCall(api="detect_organ", args={"organ": "brain"}),
        ApiCall(api="execute_robot"),
    ]
    kinds = _kinds(_plan(steps, edges=[(0, 1), (1, 2), (2, 7)]), ultrasound_graph)
    assert sorted(kinds) == ["bad_args", "edge_index", "unknown_api"]


def test_ensure_valid_raises_with_violations(ultrasound_graph: ApiGraph) -> None:
    plan = _plan([ApiCall(api="increase_force", args={"delta_n": 50})])
    with pytest.raises(PlanValidationError, match=r"plan rejected: .*maximum") as info:
        ensure_valid(plan, ultrasound_graph)
    assert isinstance(info.value, ValueError)
    assert [v.kind for v in info.value.violations] == ["bad_args"]
    clone = pickle.loads(pickle.dumps(info.value))
    assert clone.violations == info.value.violations and str(clone) == str(info.value)


def test_plan_defaults_and_round_trip() -> None:
    plan = _plan(PAPER_CHAIN)
    other = _plan(PAPER_CHAIN)
    assert plan.schema_version == SCHEMA_VERSION and plan.intent == "robot"
    assert len(plan.plan_id) == 32 and plan.plan_id != other.plan_id
    assert plan.created_at.tzinfo is not None
    assert abs((datetime.now(UTC) - plan.created_at).total_seconds()) < 60
    again = Plan.model_validate_json(plan.model_dump_json())
    assert again == plan and again.edges == [(0, 1), (1, 2), (2, 3), (3, 4)]


@pytest.mark.parametrize(
    "change",
    [
        {"schema_version": SCHEMA_VERSION + 1},
        {"intent": "unsure"},
        {"created_at": "2025-01-01T00:00:00"},  # naive time: ambiguous on the wire
        {"surprise": 1},
    ],
)
def test_plan_model_rejects(change: dict) -> None:
    data = {"request": "r", "graph_id": "ultrasound", "planner": "test", **change}
    with pytest.raises(ValidationError):
        Plan.model_validate(data)
