"""Argument filling: a value the subtask spells out is taken as it is; anything less clear goes to the
likelihood chooser, which must never be asked when the answer is written in the subtask."""

from __future__ import annotations

from typing import Any

import pytest

from server.planner.arguments import fill_args, qualifier_value, verbatim_value
from shared.api_graph import ApiGraph


@pytest.mark.parametrize(("subtask", "values", "expected"), [
    ("Change the ultrasound probe to curvilinear probe", ["linear", "curvilinear"], "curvilinear"),
    ("Change the ultrasound probe to linear probe", ["linear", "curvilinear"], "linear"),  # not inside "curvi…"
    ("Segment gallbladder from real-time ultrasound image", ["bladder", "gallbladder"], "gallbladder"),
    ("Segment bladder from real-time ultrasound image", ["bladder", "gallbladder"], "bladder"),
    ("Publish report to vascular surgery department", ["vascular_surgery", "radiology"], "vascular_surgery"),
    ("Place the patient supine", ["supine", "supine_neck_extended"], None),  # inside a longer value
    ("Look at the liver and the kidney", ["kidney", "liver"], None),  # two named: not for string matching
    ("Scan the organ", ["kidney", "liver"], None),
])
def test_verbatim_value(subtask: str, values: list[str], expected: str | None) -> None:
    assert verbatim_value(subtask, values) == expected


class RecordingChooser:
    """A chooser that records being asked and answers the first listed value."""

    def __init__(self) -> None:
        self.asked: list[str] = []

    def choose_api(self, request: str, subtask: str) -> str:  # pragma: no cover - not used here
        raise AssertionError("not used")

    def choose_value(self, request: str, subtask: str, api: str, param: str, values: list[Any]) -> Any:
        self.asked.append(param)
        return values[0]


def test_fill_args_asks_the_chooser_only_when_the_subtask_is_unclear(ultrasound_graph: ApiGraph) -> None:
    chooser = RecordingChooser()
    named = fill_args(chooser, ultrasound_graph, "scan my belly", "Change the ultrasound probe to curvilinear probe",
                      "change_probe")
    assert named == {"probe": "curvilinear"} and chooser.asked == []
    vague = fill_args(chooser, ultrasound_graph, "scan my belly", "Pick a probe for the belly", "change_probe")
    assert chooser.asked == ["probe"] and vague == {"probe": "linear"}


def test_a_vague_later_step_keeps_the_organ_an_earlier_step_chose(ultrasound_graph: ApiGraph) -> None:
    chooser = RecordingChooser()
    carried: dict[str, Any] = {}
    first = fill_args(chooser, ultrasound_graph, "my belly hurts", "Use camera to detect the gallbladder area",
                      "detect_organ", carried)
    later = fill_args(chooser, ultrasound_graph, "my belly hurts", "Segment fat area from the image",
                      "segment_organ", carried)
    assert first == later == {"organ": "gallbladder"} and chooser.asked == []
    named = fill_args(chooser, ultrasound_graph, "liver then kidney", "Segment the kidney", "segment_organ", carried)
    assert named == {"organ": "kidney"} and carried["organ"] == "kidney"  # a named organ always wins
    alone = fill_args(chooser, ultrasound_graph, "x", "Segment fat area from the image", "segment_organ")
    assert chooser.asked == ["organ"] and alone == {"organ": "carotid_artery"}  # no plan context: the chooser


def test_the_value_the_request_names_beats_the_subtasks_paraphrase(ultrasound_graph: ApiGraph) -> None:
    """The subtask copied its worked example's kidney and nephrology; the request named the bladder and
    urology, and the plan must scan and report what was asked."""
    chooser = RecordingChooser()
    request = "Bladder volume pre-TURP, results to urology."
    detect = fill_args(chooser, ultrasound_graph, request, "Use camera to detect the kidney area on the flank",
                       "detect_organ")
    report = fill_args(chooser, ultrasound_graph, request, "Publish report to nephrology department", "publish_report")
    assert detect == {"organ": "bladder"} and report == {"department": "urology"} and chooser.asked == []
    # Two organs in the request: each step's own subtask decides.
    both = fill_args(chooser, ultrasound_graph, "Scan the liver, then the spleen", "Segment spleen from the image",
                     "segment_organ")
    assert both == {"organ": "spleen"}


@pytest.mark.parametrize(("text", "organ", "expected"), [
    ("Scan the patient's left kidney", "kidney", "left"),
    ("scan the LEFT carotid artery please", "carotid_artery", "left"),  # the organ's first word is enough
    ("Image the kidney on the right", "kidney", "right"),
    ("Check the carotid artery, right side", "carotid_artery", "right"),
    ("right-sided femoral pulse is weak", "femoral_artery", "right"),
    ("Scan the kidneys on the left", "kidney", "left"),
    ("Lie in left lateral decubitus, then scan the kidney", "kidney", None),  # "left" not next to the organ
    ("Scan the left and right kidney", "kidney", None),  # both sides: not one to pick
    ("The left kidney first, then the right kidney", "kidney", None),
    ("Scan the kidney", "kidney", None),
    ("My left side hurts, scan the liver", "liver", None),
])
def test_a_side_is_taken_only_where_the_text_puts_it_next_to_the_organ(text: str, organ: str,
                                                                        expected: str | None) -> None:
    assert qualifier_value([text], ["left", "right"], organ) == expected


def test_the_side_of_a_paired_organ_is_never_guessed(ultrasound_graph: ApiGraph) -> None:
    """``detect_organ.side`` qualifies the organ: set from the subtask, else from the request, when it
    names it next to the organ; otherwise left out (the robot's default side), and never asked of the
    model, which would pick one of two sides at random for a request that named none."""
    chooser = RecordingChooser()
    named = fill_args(chooser, ultrasound_graph, "scan my neck", "Use camera to detect the left carotid artery area",
                      "detect_organ")
    assert named == {"organ": "carotid_artery", "side": "left"} and chooser.asked == []
    from_request = fill_args(chooser, ultrasound_graph, "Please scan the right kidney",
                             "Use camera to detect the kidney area", "detect_organ")
    assert from_request == {"organ": "kidney", "side": "right"}
    unnamed = fill_args(chooser, ultrasound_graph, "scan my belly", "Use camera to detect the kidney area",
                        "detect_organ")
    assert unnamed == {"organ": "kidney"} and chooser.asked == []
    vague = fill_args(chooser, ultrasound_graph, "my left flank hurts", "Find the organ", "detect_organ")
    assert chooser.asked == ["organ"] and "side" not in vague  # the organ was chosen; no side was guessed
    assert ultrasound_graph.validate_args("detect_organ", named) == []
    assert ultrasound_graph.validate_args("detect_organ", {"organ": "kidney", "side": "middle"})
