"""Argument filling: a value the subtask spells out is taken as it is; anything less clear goes to the
likelihood chooser, which must never be asked when the answer is written in the subtask."""

from __future__ import annotations

from typing import Any

import pytest

from server.planner.arguments import fill_args, verbatim_value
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
