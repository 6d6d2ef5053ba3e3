"""Decomposition of a request into numbered subtasks, in the paper's "Step 1. … Step N. Done" style."""

from __future__ import annotations

import re
from collections.abc import Sequence

from server.llm.base import LLMBackend

_HEADER = "A robotic ultrasound scanner turns each request into numbered steps.\n\n"
#: Worked examples in the paper's wording. Short live-control ones come first and the long scan last:
#: a 135M model copies the most recent example, and scans are the commonest request.
_EXAMPLES: tuple[tuple[str, str], ...] = (
    ("Stop, please.", "Step 1. Interrupt the robot. Step 2. Done"),
    ("You're pressing too hard.", "Step 1. Decrease the contact force. Step 2. Done"),
    ("Check the carotid artery.",
     ("Step 1. Change the ultrasound probe to linear probe. Step 2. Use camera to detect the carotid artery "
     "area on the side of the neck. Step 3. Execute robotic scanning. Step 4. Segment carotid artery from "
     "real-time ultrasound image. Step 5. Publish report to vascular surgery department. Step 6. Done")),
    ("Scan the patient's spleen and send the report to gastroenterology.",
     ("Step 1. Change the ultrasound probe to curvilinear probe. Step 2. Use camera to detect the spleen area "
     "on upper left part of abdomen. Step 3. Execute robotic scanning. Step 4. Segment spleen from real-time "
     "ultrasound image. Step 5. Publish report to gastroenterology department. Step 6. Done")),
)
#: The prompt ends inside the first step so the model cannot wander off the format.
STEP_OPENING = "Step 1."

#: The knowledge adapter trained on the Instruction Set (``uspilot train adapter robot``).
ROBOT_ADAPTER = "robot"

_STEP = re.compile(r"Step\s*\d+\s*[.:)]\s*", re.IGNORECASE)
_DONE = re.compile(r"^\s*done\b", re.IGNORECASE)


def decomposition_prompt(request: str, examples: Sequence[tuple[str, str]] = _EXAMPLES, header: str = _HEADER) -> str:
    """The few-shot completion prompt whose continuation is the numbered subtask text.

    Other domains (UltraTool, TMDB) pass their own examples and header, written in the same format.
    """
    shots = "".join(f"Request: {r}\nSteps: {s}\n\n" for r, s in examples)
    return f"{header}{shots}Request: {request.strip()}\nSteps: {STEP_OPENING}"


def adapter_prompt(request: str, header: str = _HEADER) -> str:
    """The zero-shot prompt the robot adapter is trained on and runs with: the adapter has learned the
    step format, so the few-shot examples (~300 tokens a decomposition) are not needed."""
    return f"{header}Request: {request.strip()}\nSteps: {STEP_OPENING}"


def format_steps(subtasks: Sequence[str]) -> str:
    """Subtasks in the "Step 1. … Step N. Done" form the examples use (without the leading "Step 1.")."""
    return " ".join(f"Step {i}. {s.rstrip('.')}." for i, s in enumerate([*subtasks, "Done"], 1)).rstrip(".")


def parse_subtasks(text: str, limit: int) -> list[str]:
    """The subtask sentences in ``text``, without numbering, stopping at "Done" or ``limit``.

    Free text without any "Step N." marker counts as a single subtask, so a terse model output still
    yields something the API selector can map.
    """
    subtasks: list[str] = []
    for part in (p.strip(" \n\t-;") for p in _STEP.split(text)):
        if not part:
            continue
        if _DONE.match(part):
            break
        subtasks.append(part.splitlines()[0].strip())
        if len(subtasks) >= limit:
            break
    return subtasks


def decompose(llm: LLMBackend, request: str, *, limit: int, max_new_tokens: int, adapter: str | None = None,
              prompt: str | None = None, examples: Sequence[tuple[str, str]] | None = None) -> tuple[list[str], str]:
    """(subtasks, raw step text) for one request.

    ``prompt``: a ready prompt from :func:`decomposition_prompt`; ``examples``: (request, steps) pairs to
    show instead of the fixed ones (``server.planner.exemplars``: the nearest training requests), with any
    adapter. With neither, the robot adapter runs zero-shot and the base model on the fixed examples.
    """
    if prompt is None and examples:
        prompt = decomposition_prompt(request, examples)
    if prompt is None:
        prompt = adapter_prompt(request) if llm.resolve_adapter(adapter) == ROBOT_ADAPTER else decomposition_prompt(request)
    continuation = llm.generate([prompt], max_new_tokens=max_new_tokens,
                                adapter=adapter, stop=["Done", "\nRequest:", "\n\n"])[0]
    raw = f"{STEP_OPENING} {continuation}"
    return parse_subtasks(raw, limit), raw
