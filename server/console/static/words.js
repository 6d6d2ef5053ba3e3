// Plain words for the people at the bedside: each API step, organ, side, probe and department as a
// sonographer would say it. The API names, arguments, method names and ids stay available under
// "Details" (body.details) for engineers; nothing here decides anything, it only describes.

const spaced = (id) => String(id ?? "").replaceAll("_", " ");

const ORGAN = { carotid_artery: "carotid artery", femoral_artery: "femoral artery" };
const POSITION = { supine: "on their back", supine_neck_extended: "on their back with the neck extended",
  prone: "on their front", left_lateral_decubitus: "on their left side", right_lateral_decubitus: "on their right side",
  semi_recumbent: "half sitting up" };
const DEPARTMENT = { vascular_surgery: "vascular surgery", general_practice: "the GP" };

/** "left kidney", "thyroid", "both carotid arteries" from a step's organ and side. */
export function organWords(args) {
  const organ = ORGAN[args.organ] || spaced(args.organ);
  return args.side ? `${spaced(args.side)} ${organ}` : organ;
}

export function departmentWords(dep) { return DEPARTMENT[dep] || spaced(dep); }

/** One plan step in a sentence ("Mount the linear probe", "Find the left kidney"). */
export function stepWords(step) {
  const a = step.args || {};
  switch (step.api) {
    case "locate_patient": return "Find the patient on the table";
    case "position_patient": return `Ask the patient to lie ${POSITION[a.position] || spaced(a.position)}`;
    case "change_probe": return `Mount the ${a.probe} probe`;
    case "apply_gel": return "Put gel on the skin";
    case "detect_organ": return `Find the ${organWords(a)}`;
    case "set_imaging": return `Set the image depth to ${a.depth_cm} cm${a.gain_db !== undefined ? `, gain ${a.gain_db} dB` : ""}`;
    case "breath_hold": return `Ask the patient to hold their breath${a.seconds ? ` for ${a.seconds} s` : ""}`;
    case "execute_robot": return "Sweep the probe over the area, pressing gently";
    case "track_vessel": return `Follow the ${organWords(a)} along the neck or leg`;
    case "doppler_scan": return `Image the blood flow in the ${organWords(a)}${a.mode ? ` (${spaced(a.mode)} Doppler)` : ""}`;
    case "segment_organ": return `Outline the ${organWords(a)} in the image`;
    case "freeze_image": return "Freeze the image";
    case "measure_organ": return `Measure the ${organWords(a)}${a.metric ? ` (${spaced(a.metric)})` : ""}`;
    case "save_images": return `Save ${a.count ?? 3} images`;
    case "publish_report": return `Send the report to ${departmentWords(a.department)}`;
    case "return_home": return "Move the arm back to its resting position";
    case "interrupt": return "Pause the scan (the probe holds still)";
    case "continue": return "Resume the paused scan";
    case "increase_force": return `Press harder by ${a.delta_n ?? 1} N`;
    case "decrease_force": return `Press more gently by ${a.delta_n ?? 1} N`;
    case "emergency_stop": return "Emergency stop";
    default: return spaced(step.api);
  }
}

/** A node label short enough for the plan graph's boxes ("Linear probe", "Find kidney"). */
export function shortWords(step) {
  const a = step.args || {};
  const organ = ORGAN[a.organ] || spaced(a.organ);
  const short = { locate_patient: "Find patient", position_patient: "Position patient",
    change_probe: `${spaced(a.probe)} probe`, apply_gel: "Apply gel", detect_organ: `Find ${organ}`,
    set_imaging: `Depth ${a.depth_cm} cm`, breath_hold: "Breath hold", execute_robot: "Sweep probe",
    track_vessel: "Follow vessel", doppler_scan: "Blood flow", segment_organ: `Outline ${organ}`,
    freeze_image: "Freeze image", measure_organ: `Measure ${organ}`, save_images: `Save ${a.count ?? 3} images`,
    publish_report: "Send report", return_home: "Arm to rest", interrupt: "Pause", continue: "Resume",
    increase_force: "Press harder", decrease_force: "Press gentler", emergency_stop: "E-stop" }[step.api];
  const text = short || spaced(step.api);
  return text.charAt(0).toUpperCase() + text.slice(1);
}

/** The API call as an engineer reads it: change_probe(probe=curvilinear). */
export function callText(step) {
  return `${step.api}(${Object.entries(step.args || {}).map(([k, v]) => `${k}=${v}`).join(", ")})`;
}

/** What the router made of the request, in words. */
export function intentWords(intent) {
  return { robot: "a command for the robot", medical: "a medical question", general: "a general question",
    qa: "a question", unsure: "not sure what you mean" }[intent] || spaced(intent);
}
