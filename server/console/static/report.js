// The report panel: the agent's draft (findings, what happened during the exam, measurements, key frames)
// for the operator to read, and the signature that sends it to the department (POST
// /sessions/{id}/report/sign; docs/console.md). Nothing reaches a department unsigned.

import { departmentWords, organWords } from "./words.js";
import { drawFrame } from "./frames.js";

const $ = (id) => document.getElementById(id);

function items(list, texts) {
  list.replaceChildren(...texts.map((t) => { const li = document.createElement("li"); li.textContent = t; return li; }));
}

/** Draw the report; `outline` is the segmentation overlay for its key frame ({frameId, points, organ}). */
export function showReport(rep, outline) {
  $("report-panel").hidden = false;
  $("report-panel").dataset.status = rep.status;
  const dept = departmentWords(rep.department);
  const signed = rep.status === "signed";
  $("report-state").textContent = signed
    ? `signed by ${rep.signed_by} at ${new Date(rep.signed_at).toLocaleString()} and sent to ${dept}`
    : `DRAFT — not sent to ${dept} until you sign it`;
  const p = rep.patient;
  $("report-patient").textContent = p ? `${p.display_name} · ID ${p.patient_id}${p.exam ? ` · ${p.exam}` : ""}`
    : "no patient named: enter the patient above before signing";
  $("report-dept").textContent = `${rep.organ ? `${organWords({ organ: rep.organ })} · ` : ""}to ${dept}`;
  items($("report-findings"), rep.findings);
  items($("report-events"), rep.events && rep.events.length ? rep.events : ["Nothing was changed during the exam."]);
  const rows = Object.entries(rep.measurements || {});
  if (rep.force) rows.push(["pressing force mean / max / RMSE (N)", `${rep.force.mean_n.toFixed(2)} / ${rep.force.max_n.toFixed(2)} / ${rep.force.rmse_n.toFixed(2)}`]);
  $("report-measurements").replaceChildren(...rows.map(([k, v]) => {
    const tr = document.createElement("tr");
    tr.innerHTML = "<td></td><td></td>"; tr.cells[0].textContent = k.replaceAll("_", " ");
    tr.cells[1].textContent = typeof v === "number" ? v.toFixed(2) : v;
    return tr;
  }));
  const figs = [];
  for (const kf of rep.key_frames || []) {
    const fig = document.createElement("figure");
    const canvas = document.createElement("canvas");
    const cap = document.createElement("figcaption");
    cap.textContent = `key image ${figs.length + 1}`;
    const eng = document.createElement("span"); eng.className = "eng"; eng.textContent = ` ${kf.frame_id} · t ${kf.t.toFixed(1)} s`;
    cap.append(eng);
    fig.append(canvas, cap); figs.push(fig);
    const img = new Image();
    img.onload = () => drawFrame(canvas, img, outline && kf.frame_id === outline.frameId ? outline.points : null, outline?.organ);
    img.src = kf.url;
  }
  $("report-frames").replaceChildren(...figs);
  $("report-frames").dataset.count = String(figs.length);
  $("report-sign-form").hidden = signed;
  $("report-note").value = signed ? "" : $("report-note").value;
  $("report-sign").textContent = `Sign and send to ${dept}`;
  $("report-signed-note").hidden = !(signed && rep.operator_note);
  $("report-signed-note").textContent = signed && rep.operator_note ? `Operator's note: ${rep.operator_note}` : "";
}
