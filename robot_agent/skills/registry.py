"""Which skill runs each API of the ultrasound graph: one table, checked against the graph by the tests."""

from __future__ import annotations

from robot_agent.skills import analysis, live_control, patient, probe, report, scanning, targeting
from robot_agent.skills.context import Skill

SKILLS: dict[str, Skill] = {
    "locate_patient": patient.locate_patient,
    "position_patient": patient.position_patient,
    "breath_hold": patient.breath_hold,
    "change_probe": probe.change_probe,
    "apply_gel": probe.apply_gel,
    "detect_organ": targeting.detect_organ,
    "set_imaging": targeting.set_imaging,
    "execute_robot": scanning.execute_robot,
    "track_vessel": scanning.track_vessel,
    "return_home": scanning.return_home,
    "segment_organ": analysis.segment_organ,
    "freeze_image": analysis.freeze_image,
    "measure_organ": analysis.measure_organ,
    "doppler_scan": analysis.doppler_scan,
    "save_images": analysis.save_images,
    "publish_report": report.publish_report,
    "interrupt": live_control.interrupt,
    "continue": live_control.continue_,
    "increase_force": live_control.increase_force,
    "decrease_force": live_control.decrease_force,
    "emergency_stop": live_control.emergency_stop,
}

#: APIs that never move the arm into the patient; they may run even when the exam has no target.
NON_MOTION_APIS = frozenset({"set_imaging", "breath_hold", "continue", "increase_force", "decrease_force",
                             "emergency_stop", "publish_report", "save_images"})
