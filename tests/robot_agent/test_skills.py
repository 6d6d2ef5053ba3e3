"""Every graph API runs on the simulated cell and changes the state it should (real MuJoCo, real skills).

One runner (one MuJoCo world, one renderer) serves the module, as it serves the daemon in production;
each test starts its own exam (plan id) and puts the arm back home first.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from uuid import uuid4

import numpy as np
import pytest

from robot_agent.control.cycle import CycleDecision, CycleSample, Verdict
from robot_agent.protocols import full_exam, sweep_only
from robot_agent.runner import SimRunner, failure_reason
from robot_agent.settings import AgentSettings
from robot_agent.skills.context import SkillError
from robot_agent.skills.registry import SKILLS
from shared import ApiGraph
from shared.streams import ReportEnvelope


class ListReports:
    """A ReportSink keeping what was published (the Redis sink is tested with the daemon)."""

    def __init__(self) -> None:
        self.reports: list[ReportEnvelope] = []

    def publish_report(self, report: ReportEnvelope) -> str:
        self.reports.append(report)
        return f"{len(self.reports)}-0"


@pytest.fixture(scope="module")
def runner(tmp_path_factory: pytest.TempPathFactory) -> Iterator[SimRunner]:
    base = AgentSettings()
    out = tmp_path_factory.mktemp("exams")
    settings = base.model_copy(update={"exam": base.exam.model_copy(update={"output_dir": out})})
    r = SimRunner(settings, reports=ListReports())
    yield r
    r.close()


def _fresh(runner: SimRunner) -> str:
    runner.safe_stop("test setup")
    runner.motion.home()
    return uuid4().hex


def _run(runner: SimRunner, plan_id: str, steps: list[tuple[str, dict]], guard=None) -> list:
    outs = []
    for i, (api, args) in enumerate(steps):
        outs.append(runner.run_call(plan_id, i, api, args, guard))
    return outs


def test_every_graph_api_has_a_skill(ultrasound_graph: ApiGraph) -> None:
    assert set(SKILLS) == set(ultrasound_graph.names())


def test_standard_exam_plans_are_valid_for_every_organ(ultrasound_graph: ApiGraph) -> None:
    from robot_agent.sim import anatomy

    for name in {o.name for o in anatomy.ORGANS}:
        plan = full_exam(name, ultrasound_graph)
        assert plan.steps[-1].api == "return_home"
        assert any(s.api == "execute_robot" for s in plan.steps)
        assert sweep_only(name, ultrasound_graph).steps[1].args == {"organ": name}


def test_full_liver_exam_runs_every_step_and_leaves_a_report(runner: SimRunner, ultrasound_graph: ApiGraph) -> None:
    plan = full_exam("liver", ultrasound_graph, plan_id=_fresh(runner))
    outs = [runner.run_call(plan.plan_id, i, c.api, c.args, None) for i, c in enumerate(plan.steps)]
    by_api = {c.api: o for c, o in zip(plan.steps, outs)}
    assert [o.status for o in outs] == ["completed"] * len(outs), [(c.api, o.detail) for c, o in zip(plan.steps, outs)]
    state = runner.state
    assert state.patient is not None and state.patient["body_length_m"] > 0.8
    assert state.patient_position == "supine"
    assert state.gel_applied
    assert by_api["detect_organ"].result["localisation_error_m"] < 0.02
    assert state.depth_cm == 16.0 and runner.imaging.depth_cm == 16.0
    scan = by_api["execute_robot"].result
    assert scan["in_contact"] and scan["sweep_frames"] > 20
    assert abs(scan["force_mean_n"] - 5.0) < 0.3 and scan["force_max_n"] < runner.settings.limits.max_force_n
    assert by_api["segment_organ"].result["dice"] > 0.8
    measured = by_api["measure_organ"].result
    assert measured["metric"] == "size" and abs(measured["error"]) < 10.0
    saved = by_api["save_images"].result
    assert saved["saved"] >= 1 and all((Path(saved["folder"]) / f"{f}.png").is_file() for f in saved["frame_ids"])
    report = runner.reports.reports[-1]  # type: ignore[union-attr]
    assert report.department == "hepatology" and report.plan_id == plan.plan_id and report.organ == "liver"
    assert report.status == "draft" and report.signed_by is None and "Outlined the liver" in " ".join(report.findings)
    assert report.force is not None and abs(report.force.mean_n - 5.0) < 0.5
    assert Path(by_api["publish_report"].result["file"]).is_file()
    assert not runner.world.in_contact() and by_api["return_home"].result["home"]


def test_probe_change_goes_to_the_rack_and_swaps_the_probe(runner: SimRunner) -> None:
    plan_id = _fresh(runner)
    before = runner.world.mounted_probe
    other = "linear" if before == "curvilinear" else "curvilinear"
    runner.state.gel_applied = True
    t0 = runner.world.time
    out = runner.run_call(plan_id, 0, "change_probe", {"probe": other}, None)
    assert out.status == "completed" and out.result == {"probe": other, "changed": True, "previous": before}
    assert runner.world.mounted_probe == other
    assert runner.world.time - t0 > 2.0  # it really moved (to the rack and back), not just flipped a flag
    assert np.allclose(runner.world.q, runner.world.home_q, atol=0.02)
    again = runner.run_call(plan_id, 1, "change_probe", {"probe": other}, None)
    assert again.status == "completed" and again.result["changed"] is False


def test_steps_without_their_preconditions_fail_without_motion(runner: SimRunner) -> None:
    plan_id = _fresh(runner)
    q0 = runner.world.q.copy()
    for api, args, why in [("execute_robot", {}, "detect_organ must run first"),
                           ("segment_organ", {"organ": "liver"}, "not on the skin"),
                           ("freeze_image", {}, "not on the skin"),
                           ("doppler_scan", {"organ": "liver"}, "not on the skin")]:
        out = runner.run_call(plan_id, 0, api, args, None)
        assert out.status == "failed" and why in out.detail, (api, out.detail)
    assert np.allclose(runner.world.q, q0, atol=1e-3)


def test_bad_arguments_are_refused_before_the_skill_runs(runner: SimRunner) -> None:
    plan_id = _fresh(runner)
    assert runner.run_call(plan_id, 0, "set_imaging", {"depth_cm": 99}, None).status == "failed"
    assert runner.state.depth_cm is None
    out = runner.run_call(plan_id, 1, "fly_away", {}, None)
    assert out.status == "failed" and "not an API" in out.detail


class AbortAfter:
    """A guard that aborts once ``n`` in-contact cycles have passed (an e-stop arriving mid-sweep)."""

    def __init__(self, n: int) -> None:
        self.n, self.seen, self.after = n, 0, []

    def on_cycle(self, sample: CycleSample) -> CycleDecision:
        if sample.in_contact:
            self.seen += 1
        if self.seen > self.n:
            self.after.append(sample)
            return CycleDecision(Verdict.ABORT, reason="test e-stop")
        return CycleDecision()


def test_an_abort_mid_sweep_interrupts_the_step_and_stops_the_arm(runner: SimRunner) -> None:
    plan_id = _fresh(runner)
    assert runner.run_call(plan_id, 0, "change_probe", {"probe": "curvilinear"}, None).status == "completed"
    assert runner.run_call(plan_id, 1, "detect_organ", {"organ": "liver"}, None).status == "completed"
    guard = AbortAfter(400)
    out = runner.run_call(plan_id, 1, "execute_robot", {}, guard)
    assert out.status == "interrupted" and "test e-stop" in out.detail
    assert np.linalg.norm(runner.world.tcp_velocity()) < 2e-3
    assert guard.after and guard.after[0].in_contact  # stopped where it was: in contact, not thrown off


def test_force_steps_move_the_setpoint_within_the_controller_range(runner: SimRunner) -> None:
    plan_id = _fresh(runner)
    adm = runner.motion.admittance
    start = adm.state.target_n
    up = runner.run_call(plan_id, 0, "increase_force", {"delta_n": 2.0}, None)
    assert up.status == "completed" and up.result["setpoint_n"] == pytest.approx(start + 2.0)
    for _ in range(5):
        runner.run_call(plan_id, 1, "increase_force", {"delta_n": 5.0}, None)
    assert adm.state.target_n == adm.config.setpoint_max_n  # clamped, never above the configured range
    down = runner.run_call(plan_id, 2, "decrease_force", {}, None)
    assert down.result["setpoint_n"] == pytest.approx(adm.config.setpoint_max_n - 1.0)
    adm.request_setpoint(adm.config.default_setpoint_n)


def test_vessel_exam_tracks_the_lumen_and_measures_flow(runner: SimRunner, ultrasound_graph: ApiGraph) -> None:
    plan = full_exam("carotid_artery", ultrasound_graph, plan_id=_fresh(runner))
    outs = {}
    for i, c in enumerate(plan.steps):
        if c.api in ("locate_patient", "position_patient", "apply_gel", "save_images", "publish_report"):
            continue
        outs[c.api] = runner.run_call(plan.plan_id, i, c.api, c.args, None)
        assert outs[c.api].status == "completed", (c.api, outs[c.api].detail)
    track = outs["track_vessel"].result
    assert track["final_offset_mm"] < 3.0 and track["lost_frames"] == 0
    flow = outs["doppler_scan"].result
    assert flow["flow_detected"] and flow["insonation_deg"] <= 60.0  # steered and tilted: angle-correctable
    assert flow["measurements"]["peak_systolic_m_s"] == pytest.approx(0.85, abs=0.1)  # the configured PSV
    assert outs["segment_organ"].result["dice"] > 0.8
    assert abs(outs["measure_organ"].result["value"] - 8.0) < 3.0  # an 8 mm artery


class OperatorGuard:
    """The parts of the daemon's guard the live-control steps use: an operator says 'continue' after
    ``release_after`` cycles, and an e-stop latches."""

    def __init__(self, release_after: int) -> None:
        self.held, self.estopped, self.cycles, self.release_after = False, False, 0, release_after
        self.applied: list[str] = []

    def apply(self, env) -> None:  # type: ignore[no-untyped-def]
        self.applied.append(env.action)
        self.estopped = self.estopped or env.action == "estop"

    def on_cycle(self, sample: CycleSample) -> CycleDecision:
        self.cycles += 1
        if self.held and self.cycles >= self.release_after:
            self.held = False
        return CycleDecision(Verdict.HOLD if self.held else Verdict.RUN)


def test_interrupt_step_holds_until_continue_and_emergency_stop_latches(runner: SimRunner) -> None:
    plan_id = _fresh(runner)
    guard = OperatorGuard(release_after=150)
    q0 = runner.world.q.copy()
    out = runner.run_call(plan_id, 0, "interrupt", {}, guard)
    assert out.status == "completed" and out.result["held"] and out.result["held_s"] >= 0.2
    assert guard.cycles >= 150 and np.allclose(runner.world.q, q0, atol=1e-3)  # held still, did not move
    resumed = runner.run_call(plan_id, 1, "continue", {}, guard)
    assert resumed.status == "completed" and resumed.result == {"resumed": False}
    stop = runner.run_call(plan_id, 2, "emergency_stop", {}, guard)
    assert stop.status == "completed" and guard.applied == ["estop"] and stop.result["latched"]


def test_a_camera_step_parks_an_arm_left_over_the_patient(runner: SimRunner) -> None:
    """After a stopped sweep the arm hovers over the body, in the camera's view: the camera steps park it
    first, so localisation works again (it failed for good before, until the arm was homed by hand)."""
    plan_id = _fresh(runner)
    assert runner.run_call(plan_id, 0, "change_probe", {"probe": "curvilinear"}, None).status == "completed"
    assert runner.run_call(plan_id, 1, "detect_organ", {"organ": "liver"}, None).status == "completed"
    out = runner.run_call(plan_id, 2, "execute_robot", {}, AbortAfter(400))
    assert out.status == "interrupted"
    runner.safe_stop("step 2 interrupted")  # what the agent does: the probe is lifted, the arm stays there
    assert not runner.world.in_contact()
    assert np.abs(runner.world.q - runner.world.home_q).max() > 0.3  # over the patient, not parked
    again = runner.run_call(plan_id + "-2", 0, "detect_organ", {"organ": "liver"}, None)
    assert again.status == "completed", again.detail
    assert np.abs(runner.world.q - runner.world.home_q).max() < 0.01
    assert again.result["localisation_error_m"] < 0.02


def test_a_named_side_is_scanned_and_judged_on_that_side(runner: SimRunner) -> None:
    """"The left carotid": detect_organ targets the left instance (patient frame y < 0, +y is the
    patient's right), and the later steps judge that instance: segmenting the left carotid's view is
    scored against the left carotid's mask (before, against the right one's)."""
    plan_id = _fresh(runner)
    steps = [("change_probe", {"probe": "linear"}), ("detect_organ", {"organ": "carotid_artery", "side": "left"}),
             ("execute_robot", {}), ("segment_organ", {"organ": "carotid_artery"})]
    outs = _run(runner, plan_id, steps)
    assert [o.status for o in outs] == ["completed"] * 4, [o.detail for o in outs]
    assert outs[1].result["organ"] == "carotid_artery_left"
    target = runner.state.target
    assert target is not None and target.organ_key == "carotid_artery_left"
    assert all(runner.world.world_to_patient(p)[1] < -0.01 for p in target.path_points)
    assert outs[3].result["organ"] == "carotid_artery_left" and outs[3].result["dice"] > 0.8


def test_a_side_the_organ_does_not_have_is_refused_without_motion(runner: SimRunner) -> None:
    plan_id = _fresh(runner)
    q0 = runner.world.q.copy()
    out = runner.run_call(plan_id, 0, "detect_organ", {"organ": "spleen", "side": "right"}, None)
    assert out.status == "failed" and "spleen" in out.detail and "no side 'right'" in out.detail
    assert np.allclose(runner.world.q, q0, atol=1e-6) and runner.state.target is None


def test_a_failed_step_always_has_a_reason() -> None:
    """The step event's detail is all the session shows of a failure: never empty, whatever was raised."""
    assert failure_reason("detect_organ", SkillError("detect_organ: no patient")) == "detect_organ: no patient"
    assert failure_reason("detect_organ", SkillError()) == "detect_organ: SkillError (raised without a message)"


def test_the_report_says_what_happened_during_the_exam() -> None:
    """Pauses, resumes and force changes reach the draft report in order, with the set-point's start and end."""
    from robot_agent.sim.anatomy import organ_words
    from robot_agent.skills.report import exam_events
    from robot_agent.skills.state import ExamState
    from shared.streams import ControlEnvelope

    state = ExamState(force_log=[(0.0, 4.9, 5.0), (1.0, 5.4, 5.5), (2.0, 5.5, 5.5)])
    controls = [ControlEnvelope(robot_id="r1", action="interrupt"), ControlEnvelope(robot_id="r1", action="continue"),
                ControlEnvelope(robot_id="r1", action="increase_force", delta_n=0.5)]
    events = exam_events(state, controls)
    assert [e.split(": ", 1)[1] for e in events[:3]] == [
        "paused by the operator.", "resumed.", "pressing force raised by 0.5 N on request."], events
    assert events[3] == "The pressing set-point went from 5.0 N to 5.5 N during the scan."
    assert exam_events(ExamState(force_log=[(0.0, 5.0, 5.0), (1.0, 5.0, 5.01)]), []) == []
    assert organ_words("kidney_left") == "left kidney" and organ_words("liver_right") == "liver"
    assert organ_words("carotid_artery_right") == "right carotid artery" and organ_words("spleen_left") == "spleen"
