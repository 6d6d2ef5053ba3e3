"""Ground-truth API chains and their paper-style subtask text, built from a labelled request.

A request's labels (organ, extras such as Doppler or a breath hold, department, or a single live
command) decide WHICH APIs run; the graph decides their ORDER: the chain is the canonical workflow
order filtered to the wanted APIs, with the shortest graph path inserted wherever two wanted APIs are
not directly joined. Every chain is validated against the graph before it is written.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any

from server.datasets.organs import ORGANS, side_words
from shared.api_graph import ApiCall, ApiGraph
from shared.plan import Plan, chain_edges, ensure_valid

#: Workflow order of the examination APIs (the graph's edges all point forward in this list).
CANONICAL_ORDER = (
    "locate_patient", "position_patient", "change_probe", "apply_gel", "detect_organ", "set_imaging",
    "breath_hold", "execute_robot", "track_vessel", "doppler_scan", "segment_organ", "freeze_image",
    "measure_organ", "save_images", "publish_report", "return_home",
)
#: The paper's basic examination.
BASE = ("change_probe", "detect_organ", "execute_robot", "segment_organ", "publish_report")
EXTRA_API = {"locate_patient": "locate_patient", "position_patient": "position_patient", "apply_gel": "apply_gel",
             "set_imaging": "set_imaging", "breath_hold": "breath_hold", "doppler": "doppler_scan",
             "track_vessel": "track_vessel", "freeze_image": "freeze_image", "measure": "measure_organ",
             "save_images": "save_images", "return_home": "return_home"}
SINGLE_APIS = ("interrupt", "continue", "increase_force", "decrease_force", "emergency_stop")
#: The longest chain in the set (as in the paper: 1 to 9 APIs). Extras beyond it are dropped, least
#: informative first, so a rambling request still yields a plan a sonographer would run.
MAX_CHAIN = 9
DROP_ORDER = ("apply_gel", "set_imaging", "locate_patient", "freeze_image", "position_patient", "return_home",
              "breath_hold", "save_images", "track_vessel", "measure_organ", "doppler_scan")


@dataclass(frozen=True)
class ChainSpec:
    """The labels of one request, from which its chain follows."""

    kind: str  # direct | symptom | single
    organ: str | None = None
    side: str | None = None
    extras: tuple[str, ...] = ()
    department: str | None = None
    api: str | None = None
    delta_n: float | None = None
    #: For partial workflows ("just find the kidney"): only these base APIs, in order.
    only: tuple[str, ...] = field(default_factory=tuple)


class NoPathError(ValueError):
    def __init__(self, source: str, target: str, graph_id: str) -> None:
        super().__init__(f"no path from {source} to {target} in graph {graph_id!r}")
        self.source, self.target = source, target


def _shortest_path(graph: ApiGraph, source: str, target: str) -> list[str]:
    """Nodes strictly between ``source`` and ``target`` on a shortest directed path."""
    path = graph.path_between(source, target)
    if path is None:
        raise NoPathError(source, target, graph.graph_id)
    return path


def chain_apis(graph: ApiGraph, wanted: Iterable[str]) -> list[str]:
    """The wanted APIs in workflow order, joined by shortest graph paths where needed."""
    ordered = [a for a in CANONICAL_ORDER if a in set(wanted)]
    if not ordered:
        return []
    chain = [ordered[0]]
    for api in ordered[1:]:
        if not graph.has_edge(chain[-1], api):
            chain.extend(_shortest_path(graph, chain[-1], api))
        chain.append(api)
    return chain


def _args(graph: ApiGraph, api: str, spec: ChainSpec) -> dict[str, Any]:
    args = graph.defaults(api)
    props = graph.spec(api).params.get("properties", {})
    profile = ORGANS.get(spec.organ) if spec.organ else None
    if profile and "organ" in props:
        allowed = props["organ"].get("enum", [])
        if spec.organ in allowed:
            args["organ"] = spec.organ
    if spec.side and "side" in props:  # the request named a side of a paired organ ("the left kidney")
        args["side"] = spec.side
    if api == "change_probe" and profile:
        args["probe"] = profile.probe
    if api == "publish_report" and profile:
        args["department"] = spec.department or profile.department
    if api == "measure_organ" and spec.organ:
        args["metric"] = {"carotid_artery": "intima_media_thickness", "femoral_artery": "diameter",
                          "gallbladder": "wall_thickness", "bladder": "volume", "thyroid": "volume"
                          }.get(spec.organ, "size")
    if api == "position_patient" and spec.organ:
        args["position"] = {"kidney": "left_lateral_decubitus" if spec.side == "right" else "right_lateral_decubitus",
                            "spleen": "right_lateral_decubitus", "gallbladder": "left_lateral_decubitus",
                            "thyroid": "supine_neck_extended", "carotid_artery": "supine_neck_extended",
                            }.get(spec.organ, "supine")
    if api == "set_imaging" and profile:
        args["depth_cm"] = 4 if profile.probe == "linear" else 16
    if api in ("increase_force", "decrease_force") and spec.delta_n is not None:
        args["delta_n"] = spec.delta_n
    return args


def build_chain(graph: ApiGraph, spec: ChainSpec) -> list[ApiCall]:
    if spec.kind == "single":
        if spec.api not in SINGLE_APIS:
            raise ValueError(f"unknown single API {spec.api!r}")
        return [ApiCall(api=spec.api, args=_args(graph, spec.api, spec))]
    if spec.organ not in ORGANS:
        raise ValueError(f"unknown organ {spec.organ!r}")
    wanted = set(spec.only or BASE) | {EXTRA_API[e] for e in spec.extras}
    if "doppler_scan" in wanted and spec.organ not in (graph.enum("doppler_scan", "organ") or []):
        wanted.discard("doppler_scan")
    if "track_vessel" in wanted and spec.organ not in (graph.enum("track_vessel", "organ") or []):
        wanted.discard("track_vessel")
    while True:
        try:
            chain = chain_apis(graph, wanted)
            break
        except NoPathError as exc:
            # Two extras on parallel branches (e.g. freeze_image and segmentation): drop the optional one.
            culprit = next((a for a in (exc.source, exc.target) if a in DROP_ORDER), None)
            if culprit is None:
                raise
            wanted.discard(culprit)
    for optional in DROP_ORDER:
        if len(chain) <= MAX_CHAIN:
            break
        if optional in wanted:
            wanted.discard(optional)
            chain = chain_apis(graph, wanted)
    return [ApiCall(api=a, args=_args(graph, a, spec)) for a in chain]


_SENTENCES = {
    "locate_patient": lambda c, s: "Use camera to locate the patient on the table.",
    "position_patient": lambda c, s: f"Ask the patient to take the {c.args['position'].replace('_', ' ')} position.",
    "change_probe": lambda c, s: f"Change the ultrasound probe to {c.args['probe']} probe.",
    "apply_gel": lambda c, s: "Apply gel to the probe.",
    "detect_organ": lambda c, s: (f"Use camera to detect the {side_words(s.organ, s.side)} area on "
                                  f"{ORGANS[s.organ].area}."),
    "set_imaging": lambda c, s: f"Set the imaging depth to {c.args['depth_cm']} cm.",
    "breath_hold": lambda c, s: f"Ask the patient to hold their breath for {c.args['seconds']} seconds.",
    "execute_robot": lambda c, s: "Execute robotic scanning.",
    "track_vessel": lambda c, s: f"Track the {side_words(s.organ, s.side)} with the probe.",
    "doppler_scan": lambda c, s: f"Acquire {c.args['mode'].replace('_', ' ')} Doppler images of the "
                                 f"{side_words(s.organ, s.side)}.",
    "freeze_image": lambda c, s: "Freeze the ultrasound image.",
    "segment_organ": lambda c, s: f"Segment {side_words(s.organ, s.side)} from real-time ultrasound image.",
    "measure_organ": lambda c, s: f"Measure the {c.args['metric'].replace('_', ' ')} of the "
                                  f"{side_words(s.organ, s.side)}.",
    "save_images": lambda c, s: f"Save {c.args['count']} ultrasound images.",
    "publish_report": lambda c, s: f"Publish report to {c.args['department'].replace('_', ' ')} department.",
    "return_home": lambda c, s: "Return the robot arm to its home position.",
    "interrupt": lambda c, s: "Interrupt the robot.",
    "continue": lambda c, s: "Continue the interrupted scan.",
    "increase_force": lambda c, s: f"Increase the contact force by {c.args['delta_n']:g} N.",
    "decrease_force": lambda c, s: f"Decrease the contact force by {c.args['delta_n']:g} N.",
    "emergency_stop": lambda c, s: "Stop the robot immediately.",
}


def subtask_text(chain: Sequence[ApiCall], spec: ChainSpec) -> str:
    """The robot adapter's target output, in the paper's "Step 1. … Step N. Done" style."""
    steps = [f"Step {i}. {_SENTENCES[c.api](c, spec)}" for i, c in enumerate(chain, 1)]
    return " ".join([*steps, f"Step {len(chain) + 1}. Done"])


def validated_chain(graph: ApiGraph, spec: ChainSpec, request: str) -> list[ApiCall]:
    """The chain for ``spec``, refused unless the graph allows every step, argument and edge."""
    chain = build_chain(graph, spec)
    ensure_valid(Plan(request=request or "-", graph_id=graph.graph_id, steps=chain,
                      edges=chain_edges(len(chain)), planner="dataset"), graph)
    return chain
