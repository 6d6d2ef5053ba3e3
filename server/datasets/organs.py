"""What the workflow needs to know about each target body part: probe, where the camera looks, and
which department reads the report by default. One table, used by the chain builder and the texts."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class OrganProfile:
    organ: str
    #: How the paper's subtask text names it ("carotid artery").
    words: str
    #: Linear for superficial structures and vessels, curvilinear for abdominal organs.
    probe: str
    #: Where the camera looks, in the paper's wording ("upper left part of abdomen").
    area: str
    department: str
    #: Hidden by ribs or bowel gas unless the patient holds a breath: the workflow may add a breath hold.
    breath_hold_helps: bool = False


ORGANS: dict[str, OrganProfile] = {p.organ: p for p in (
    OrganProfile("carotid_artery", "carotid artery", "linear", "the side of the neck", "vascular_surgery"),
    OrganProfile("thyroid", "thyroid", "linear", "the front of the neck", "endocrinology"),
    OrganProfile("liver", "liver", "curvilinear", "upper right part of abdomen", "hepatology", True),
    OrganProfile("kidney", "kidney", "curvilinear", "the flank", "nephrology", True),
    OrganProfile("spleen", "spleen", "curvilinear", "upper left part of abdomen", "gastroenterology", True),
    OrganProfile("femoral_artery", "femoral artery", "linear", "the groin", "vascular_surgery"),
    OrganProfile("gallbladder", "gallbladder", "curvilinear", "upper right part of abdomen under the ribs",
                 "gastroenterology", True),
    OrganProfile("bladder", "bladder", "curvilinear", "lower middle part of abdomen above the pubic bone", "urology"),
    OrganProfile("pancreas", "pancreas", "curvilinear", "upper middle part of abdomen", "gastroenterology", True),
)}

#: Seen in training; the other two are held out for the test split only (unseen body parts).
SEEN_ORGANS = ("carotid_artery", "thyroid", "liver", "kidney", "spleen", "femoral_artery", "gallbladder")
UNSEEN_ORGANS = ("bladder", "pancreas")
VESSELS = ("carotid_artery", "femoral_artery")


def side_words(organ: str, side: str | None) -> str:
    """"left kidney" / "right carotid artery" when laterality is given."""
    words = ORGANS[organ].words
    return f"{side} {words}" if side else words
