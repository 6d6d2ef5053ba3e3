"""The prompted baselines on the real embedded model: router, subtask parsing, LLM+LLM planner, QA."""

from __future__ import annotations

import pytest

from server.planner.subtasks import decomposition_prompt, parse_subtasks
from server.services import RequestTextError, Services, check_request_text
from shared.plan import validate_plan
from shared.routing import Intent


def test_parse_subtasks_in_the_papers_format() -> None:
    text = ("Step 1. Change the ultrasound probe to curvilinear probe. Step 2. Use camera to detect the spleen "
            "area. Step 3. Execute robotic scanning. Step 4. Done. Step 5. never reached")
    assert parse_subtasks(text, limit=10) == [
        "Change the ultrasound probe to curvilinear probe.", "Use camera to detect the spleen area.",
        "Execute robotic scanning."]
    assert parse_subtasks(text, limit=2) == parse_subtasks(text, limit=10)[:2]
    assert parse_subtasks("Interrupt the robot", limit=5) == ["Interrupt the robot"]
    assert parse_subtasks("Step 1. Done", limit=5) == []


def test_decomposition_prompt_ends_inside_the_first_step() -> None:
    prompt = decomposition_prompt("  Scan the kidney  ")
    assert prompt.endswith("Request: Scan the kidney\nSteps: Step 1.")


def test_request_text_bounds() -> None:
    assert check_request_text("  scan  ") == "scan"
    with pytest.raises(RequestTextError, match="empty"):
        check_request_text(" \n ")
    with pytest.raises(RequestTextError) as info:
        check_request_text("x" * 4001)
    assert info.value.too_long
    with pytest.raises(RequestTextError, match="string"):
        check_request_text(42)


@pytest.fixture(scope="module")
def zero_shot(services: Services):  # type: ignore[no-untyped-def]
    from server.router.prompted import PromptedRouter

    return PromptedRouter(services.llm)


@pytest.mark.model
def test_router_scores_are_a_distribution(zero_shot) -> None:  # type: ignore[no-untyped-def]
    result = zero_shot.route("Please examine my thyroid")
    assert set(result.scores) == {"qa", "robot"}
    assert sum(result.scores.values()) == pytest.approx(1.0, abs=1e-4)
    assert result.intent.value == max(result.scores, key=result.scores.get)
    assert result.method == "zero-shot-prompted"


@pytest.mark.model
def test_router_separates_a_plain_question_from_a_scan_command(zero_shot) -> None:  # type: ignore[no-untyped-def]
    question = zero_shot.route("What is the capital of France?")
    command = zero_shot.route("Scan the patient's liver and send the report to hepatology.")
    assert question.intent == Intent.qa
    assert command.intent == Intent.robot
    assert command.scores["robot"] > question.scores["robot"] + 0.3


@pytest.mark.model
def test_planner_only_emits_apis_and_arguments_of_the_graph(services: Services) -> None:
    from server.planner.prompted import PromptedPlanner

    planner = PromptedPlanner(services.llm, services.graph, max_subtasks=10, subtask_tokens=120)
    out = planner.plan("Scan the patient's liver and send the report to hepatology.")
    plan = out.plan
    assert out.raw_subtasks.startswith("Step 1.")
    assert plan.subtasks and plan.steps
    assert len(plan.steps) <= len(plan.subtasks)
    kinds = {v.kind for v in validate_plan(plan, services.graph)}
    # API choice is constrained to graph names and arguments to their schemas, so only the ordering
    # (which this baseline does not constrain) can be wrong.
    assert kinds <= {"edge_not_in_graph"}
    assert plan.edges == [(i, i + 1) for i in range(len(plan.steps) - 1)]
    assert plan.planner == "llm+llm-prompted:channel"


@pytest.mark.model
def test_a_question_gets_an_empty_plan(services: Services) -> None:
    result = services.plan("What is the capital of France?")
    assert result.route.intent == Intent.qa
    assert result.plan.steps == [] and result.plan.edges == [] and result.valid


@pytest.mark.model
def test_qa_baseline_answers(services: Services) -> None:
    answer = services.answer("What organ does a gallbladder ultrasound look at?", adapter="base")
    assert len(answer.text.split()) >= 5 and answer.text[-1] in ".!?"
    assert answer.adapter == "base" and answer.method == "base-model"


@pytest.mark.model
@pytest.mark.parametrize("selection", ["channel", "direct"])
def test_both_choosers_map_paper_style_subtasks(services: Services, selection: str) -> None:
    """Both choosers return graph names and enum values; the channel one must also get the paper's
    own wording right (the direct one is the weak baseline it is compared against)."""
    from server.planner.selection import make_chooser

    chooser = make_chooser(selection, services.llm, services.graph)
    request = "Scan the patient's spleen and send the report to gastroenterology."
    cases = [("Change the ultrasound probe to curvilinear probe.", "change_probe", "probe", "curvilinear"),
             ("Use camera to detect the spleen area on upper left part of abdomen.", "detect_organ", "organ",
              "spleen"),
             ("Publish report to gastroenterology department.", "publish_report", "department",
              "gastroenterology")]
    for subtask, api, param, value in cases:
        chosen = chooser.choose_api(request, subtask)
        assert services.graph.has_api(chosen)
        values = services.graph.spec(api).params["properties"][param]["enum"]
        picked = chooser.choose_value(request, subtask, api, param, values)
        assert picked in values
        if selection == "channel":
            assert (chosen, picked) == (api, value)


def test_live_control_apis_come_from_the_graph(services: Services) -> None:
    from server.planner.live_commands import live_control_apis

    assert set(live_control_apis(services.graph)) == {
        "interrupt", "continue", "increase_force", "decrease_force", "emergency_stop"}


@pytest.mark.model
def test_stop_is_planned_as_a_single_live_control_step(services: Services) -> None:
    result = services.planner.plan("stop")
    assert [s.api for s in result.plan.steps] in (["interrupt"], ["emergency_stop"])
    assert result.plan.edges == [] and "decompose" not in result.timings_ms
    assert validate_plan(result.plan, services.graph) == []
    scan = services.planner.plan("Scan the patient's liver and send the report to hepatology.")
    assert len(scan.plan.steps) > 1 and "decompose" in scan.timings_ms


def test_answers_are_trimmed_to_whole_sentences() -> None:
    from server.qa.base_answer import trim_to_sentence

    assert trim_to_sentence("The liver filters blood. It also stores gly") == "The liver filters blood."
    assert trim_to_sentence("No sentence end here") == "No sentence end here"
    assert trim_to_sentence("Is it safe? Yes! Mostly") == "Is it safe? Yes!"
    assert trim_to_sentence("Normal size is 11.5 cm") == "Normal size is 11.5 cm"
