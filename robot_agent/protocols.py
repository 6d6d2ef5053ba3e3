"""Standard examinations, as plans: what ``uspilot sim scan`` and ``uspilot bench control`` run.

The planner builds plans from requests on the server; the robot PC needs a few of its own for
commissioning and benchmarks, without the server. They are ordinary plans, validated against the graph
before anything moves, exactly like the planner's.
"""

from __future__ import annotations

from robot_agent.sim import anatomy
from shared.api_graph import ApiCall, ApiGraph
from shared.plan import Plan, chain_edges, ensure_valid

#: Which department reads the report of each organ's examination.
DEPARTMENT = {
    "carotid_artery": "vascular_surgery", "femoral_artery": "vascular_surgery", "thyroid": "endocrinology",
    "liver": "hepatology", "gallbladder": "gastroenterology", "pancreas": "gastroenterology",
    "spleen": "radiology", "kidney": "nephrology", "bladder": "urology",
}
#: The measurement a sonographer takes first for each organ.
METRIC = {"carotid_artery": "diameter", "femoral_artery": "diameter", "thyroid": "volume", "bladder": "volume"}


def full_exam(organ_name: str, graph: ApiGraph, *, doppler: bool | None = None, plan_id: str | None = None) -> Plan:
    """Every step of a complete examination of one organ, in the graph's order."""
    organ = anatomy.organ(organ_name)
    steps = [
        ApiCall(api="locate_patient"),
        ApiCall(api="position_patient", args={"position": organ.position}),
        ApiCall(api="change_probe", args={"probe": organ.probe}),
        ApiCall(api="apply_gel"),
        ApiCall(api="detect_organ", args={"organ": organ.name}),
        ApiCall(api="set_imaging", args={"depth_cm": organ.depth_cm, "gain_db": 50}),
        ApiCall(api="execute_robot"),
    ]
    if doppler if doppler is not None else organ.vessel:
        if organ.vessel:
            steps.append(ApiCall(api="track_vessel", args={"organ": organ.name}))
        steps.append(ApiCall(api="doppler_scan", args={"organ": organ.name, "mode": "pulsed_wave"}))
    steps += [
        ApiCall(api="segment_organ", args={"organ": organ.name}),
        ApiCall(api="freeze_image"),
        ApiCall(api="measure_organ", args={"organ": organ.name, "metric": METRIC.get(organ.name, "size")}),
        ApiCall(api="save_images", args={"count": 3}),
        ApiCall(api="publish_report", args={"department": DEPARTMENT[organ.name]}),
        ApiCall(api="return_home"),
    ]
    extra = {"plan_id": plan_id} if plan_id else {}
    plan = Plan(request=f"Full ultrasound examination of the {organ.name.replace('_', ' ')}", graph_id=graph.graph_id,
                steps=steps, edges=chain_edges(len(steps)), planner="robot_agent.protocols", **extra)
    ensure_valid(plan, graph)
    return plan


def sweep_only(organ_name: str, graph: ApiGraph, plan_id: str | None = None) -> Plan:
    """The shortest scan of one organ: probe, target, sweep (for force-control benchmarks)."""
    organ = anatomy.organ(organ_name)
    steps = [ApiCall(api="change_probe", args={"probe": organ.probe}),
             ApiCall(api="detect_organ", args={"organ": organ.name}),
             ApiCall(api="execute_robot")]
    extra = {"plan_id": plan_id} if plan_id else {}
    plan = Plan(request=f"Scan the {organ.name.replace('_', ' ')}", graph_id=graph.graph_id, steps=steps,
                edges=chain_edges(len(steps)), planner="robot_agent.protocols", **extra)
    ensure_valid(plan, graph)
    return plan
