"""The LLMEG planner behind /plan on the real embedded model: valid plans by default, and replanning."""

from __future__ import annotations

import pytest

from server.bench.understanding_success import load_rows
from server.planner.live_commands import live_control_apis
from server.planner.llmeg.planner import LLMEGPlanner, ReplanError
from server.services import Services, build_planner
from server.settings import Settings
from shared.api_graph import ApiCall
from shared.plan import Plan, chain_edges, validate_plan

pytestmark = pytest.mark.model

SCAN = "Please check the patient's thyroid and send the report to endocrinology."


@pytest.fixture(scope="module")
def planner(services: Services) -> LLMEGPlanner:
    assert isinstance(services.planner, LLMEGPlanner), "LLMEG must be the default planner"
    return services.planner


def _plan(graph, apis: list[tuple[str, dict]]) -> Plan:
    steps = [ApiCall(api=a, args=args) for a, args in apis]
    return Plan(request=SCAN, graph_id=graph.graph_id, subtasks=[f"step {i}" for i in range(len(steps))],
                steps=steps, edges=chain_edges(len(steps)), planner="test")


@pytest.fixture
def thyroid_plan(services: Services) -> Plan:
    plan = _plan(services.graph, [("change_probe", {"probe": "linear"}), ("detect_organ", {"organ": "thyroid"}),
                                  ("execute_robot", {}), ("segment_organ", {"organ": "thyroid"}),
                                  ("publish_report", {"department": "endocrinology"})])
    assert validate_plan(plan, services.graph) == []
    return plan


def test_default_plan_is_valid_and_inside_the_graph(services: Services, planner: LLMEGPlanner) -> None:
    result = services.plan(SCAN)
    assert result.plan.planner == "llmeg:aligned"
    assert result.valid, result.violations
    apis = [s.api for s in result.plan.steps]
    assert apis[0] == "change_probe" and "execute_robot" in apis and apis[-1] == "publish_report"
    assert {"decompose", "embed", "select", "order", "arguments"} <= set(result.timings_ms)


def test_a_named_side_reaches_the_plan_and_an_unnamed_one_is_left_to_the_robot(services: Services) -> None:
    """Through the whole /plan pipeline on the real model: "the left carotid" puts ``side: left`` on
    detect_organ (the graph had no side before, so this request scanned the right one); a request that
    names no side gets none, so the robot's default applies."""
    left = services.plan("Scan the patient's left carotid artery and send the report to vascular surgery.")
    assert left.valid, left.violations
    detect = [s for s in left.plan.steps if s.api == "detect_organ"]
    assert detect and detect[0].args == {"organ": "carotid_artery", "side": "left"}
    plain = services.plan(SCAN)
    assert all("side" not in s.args for s in plain.plan.steps)


def test_the_default_decomposition_shows_the_nearest_training_requests(services: Services,
                                                                       planner: LLMEGPlanner) -> None:
    """The shipped settings retrieve the examples: a liver request is shown liver decompositions (the
    fixed examples' carotid, with its linear probe, used to be copied onto abdomens), the plan takes the
    curvilinear probe, and no live control (handled before decomposition) is ever shown as an example."""
    assert planner.exemplars is not None and planner.shots == 5 and planner.bridge
    text = "can i get an ultrasound of my liver please"
    shots = planner.exemplars.nearest(text, planner.shots)
    assert "liver" in shots[-1].steps.lower()
    live = set(live_control_apis(services.graph))
    live_requests = {r["instruction"].strip() for r in load_rows(split="train")
                     if len(r["api"]) == 1 and r["api"][0]["api"] in live}
    assert live_requests and not live_requests & {e.request for e in planner.exemplars.exemplars}
    # The planner itself: the router is borderline on this casual wording (robot 0.62 on float32
    # features, 0.28 on int8 ones, where medical wins), and routing is not what this test is about.
    out = planner.plan(text, check_live=False)  # as Services.plan calls it behind the live head
    assert not validate_plan(out.plan, services.graph)
    calls = {s.api: s.args for s in out.plan.steps}
    assert calls.get("change_probe") == {"probe": "curvilinear"}
    assert calls.get("detect_organ", {}).get("organ") == "liver"


def test_a_missing_exemplar_file_is_a_clear_error(services: Services, tmp_path) -> None:
    from server.llm import ModelNotAvailableError

    settings = Settings(planner={"exemplars": tmp_path / "none.jsonl"}, llm=services.settings.llm)
    with pytest.raises(ModelNotAvailableError, match="DECOMPOSE_SHOTS=fixed"):
        build_planner(settings, services.llm, services.graph)
    fixed = Settings(planner={"exemplars": tmp_path / "none.jsonl", "decompose_shots": "fixed"},
                     llm=services.settings.llm)
    assert build_planner(fixed, services.llm, services.graph).exemplars is None


def test_prompted_baseline_stays_selectable(services: Services) -> None:
    from server.planner.prompted import PromptedPlanner

    settings = Settings(planner={"method": "prompted"}, llm=services.settings.llm)
    assert isinstance(build_planner(settings, services.llm, services.graph), PromptedPlanner)


def test_missing_checkpoint_is_a_clear_error(services: Services, tmp_path) -> None:
    from server.llm import ModelNotAvailableError

    settings = Settings(planner={"checkpoint": tmp_path / "none.pt"}, llm=services.settings.llm)
    with pytest.raises(ModelNotAvailableError, match="USPILOT_PLANNER__METHOD=prompted"):
        build_planner(settings, services.llm, services.graph)


def test_interrupted_step_resumes_where_it_stopped(services: Services, planner: LLMEGPlanner,
                                                   thyroid_plan: Plan) -> None:
    out = planner.replan(thyroid_plan, 2, "interrupted", "the patient asked to pause")
    assert [s.api for s in out.plan.steps] == ["execute_robot", "segment_organ", "publish_report"]
    assert validate_plan(out.plan, services.graph) == []


def test_failed_step_goes_back_to_what_the_reason_names(services: Services, planner: LLMEGPlanner,
                                                        thyroid_plan: Plan) -> None:
    out = planner.replan(thyroid_plan, 2, "failed", "Wrong probe attached: change the ultrasound probe again.")
    assert out.plan.steps[0].api == "change_probe"
    assert validate_plan(out.plan, services.graph) == []
    retry = planner.replan(thyroid_plan, 3, "failed", "")
    assert [s.api for s in retry.plan.steps] == ["segment_organ", "publish_report"]


def test_replan_rejects_a_step_outside_the_plan(planner: LLMEGPlanner, thyroid_plan: Plan) -> None:
    with pytest.raises(ReplanError, match="outside"):
        planner.replan(thyroid_plan, 5, "failed", "x")


def test_replan_endpoint(client, thyroid_plan: Plan) -> None:
    body = {"plan": thyroid_plan.model_dump(mode="json"), "step_index": 1, "outcome": "interrupted"}
    ok = client.post("/replan", json=body)
    assert ok.status_code == 200, ok.text
    assert [s["api"] for s in ok.json()["steps"]] == ["detect_organ", "execute_robot", "segment_organ",
                                                      "publish_report"]
    assert ok.json()["valid"] is True and ok.json()["continues"] == thyroid_plan.plan_id
    bad_step = client.post("/replan", json={**body, "step_index": 9})
    assert bad_step.status_code == 422 and "outside" in bad_step.json()["detail"]
    broken = thyroid_plan.model_dump(mode="json")
    broken["steps"][0]["api"] = "teleport"
    bad_plan = client.post("/replan", json={**body, "plan": broken})
    assert bad_plan.status_code == 422
    assert client.post("/replan", json={**body, "outcome": "exploded"}).status_code == 422
