"""Filling an API's arguments for one subtask, shared by every planner.

Enumerated values are chosen by likelihood (the chooser can only return a listed value), defaults fill
the rest, and a required number without a default gets the middle of its range, which the schema
admits. A qualifier (a parameter whose schema says ``"x-qualifies": "<other parameter>"``, such as the
side of a paired organ) is never guessed: it is set only when the text names it next to the value it
qualifies ("the left kidney"), else left out so the robot's default applies. Every planner's output is
validated against the graph afterwards in any case.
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


#: Where a qualifier's word may stand relative to the first word of the qualified value: "left kidney",
#: "left-sided kidney", "kidney on the left", "carotid artery, right side".
_QUALIFIER_PATTERNS = (r"\b{q}(?:-sided)?\s+{v}\b", r"\b{v}\w*(?:\s+\w+)?\s+on\s+the\s+{q}\b",
                       r"\b{v}\w*(?:\s+\w+)?,\s+{q}\s+side\b")
#: Two qualifier words joined ("left and right kidneys", "right or left"): both sides, not one.
_JOINED = r"\b(?:{a})\s+(?:and|or|&)\s+(?:{a})\b"


def qualifier_value(texts: Sequence[str], values: Sequence[Any], qualified: Any) -> Any | None:
    """The one qualifier value a text names next to ``qualified`` ("left" in "the left carotid"), trying the
    texts in order (the subtask, then the whole request); None when none or both are named there.

    Only the qualified value's first word is needed ("left carotid" for ``carotid_artery``).
    """
    head = re.escape(spoken(qualified).split()[0].lower())
    words = [re.escape(spoken(v).strip().lower()) for v in values]
    for text in texts:
        low = text.lower()
        if re.search(_JOINED.format(a="|".join(words)), low):
            return None
        named = [v for v, w in zip(values, words, strict=True)
                 if any(re.search(p.format(q=w, v=head), low) for p in _QUALIFIER_PATTERNS)]
        if len(named) == 1:
            return named[0]
        if named:  # both named apart ("the left kidney, then the right kidney"): not for a rule to pick
            return None
    return None


def fill_args(chooser: Chooser, graph: ApiGraph, request: str, subtask: str, api: str,
              carried: dict[str, Any] | None = None) -> dict[str, Any]:
    """Arguments for ``api`` from its subtask, in this order for an enumerated one: the one value the
    request itself names verbatim; else the value the subtask names verbatim; else the value an earlier
    step of the same plan chose for a parameter of the same name (``carried``, updated here), since one
    examination is of one organ: a vague "Segment the area" after "detect the gallbladder" means the
    gallbladder; else the likelihood choice.

    The request comes first because the subtask is the model's paraphrase of it. A 135M model copies
    its nearest worked example, organ and all: "Bladder volume pre-TURP, results to urology" came out as
    "detect the kidney area … report to nephrology" (11 of the unseen-organ plans on the test split
    scanned the kidney for a bladder). A request that names two values ("the liver, then the spleen")
    leaves the choice to each step's subtask.
    """
    schema = graph.spec(api).params
    required = set(schema.get("required", []))
    args: dict[str, Any] = {}
    properties = schema.get("properties", {})
    for name, prop in properties.items():
        if "x-qualifies" in prop:
            continue  # after the value it qualifies
        if "enum" in prop:
            value = verbatim_value(request, prop["enum"])
            if value is None:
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
    for name, prop in properties.items():
        qualified = args.get(prop.get("x-qualifies", ""))
        if qualified is not None:
            value = qualifier_value((subtask, request), prop["enum"], qualified)
            if value is not None:
                args[name] = value
    return args
