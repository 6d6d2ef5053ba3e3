// The patient an exam is for: entered (or changed) before Run, shown in the banner on every screen of the
// console, sent with /execute and signed into the report. It stays in this tab only (sessionStorage);
// the project ships no patient data and the tests use made-up ones.

const KEY = "uspilot.patient";
//: The server's rule for an identifier (shared/streams.py, PATIENT_ID_PATTERN), checked here first so a
//: person sees the reason at once.
const ID_RULE = /^[A-Za-z0-9][A-Za-z0-9_.\-/]{0,63}$/;

export class PatientBanner {
  /** `els`: the banner text, the Change button, the form and its three inputs. */
  constructor(els, { onChange, onError }) {
    Object.assign(this, { els, onChange, onError });
    els.form.addEventListener("submit", (e) => { e.preventDefault(); this.submit(); });
    els.change.addEventListener("click", () => this.edit());
    const saved = sessionStorage.getItem(KEY);
    this.set(saved ? JSON.parse(saved) : null, { quiet: true });
  }

  get current() { return this.patient; }

  submit() {
    const p = { patient_id: this.els.id.value.trim(), display_name: this.els.name.value.trim(), exam: this.els.exam.value.trim() };
    if (!ID_RULE.test(p.patient_id)) {
      this.onError("Invalid patient identifier: use letters, digits, '.', '-', '_' or '/' (no spaces), as on the request form.");
      this.els.id.focus();
      return;
    }
    if (!p.display_name) { this.onError("Enter the patient's name as you will read it back to them."); this.els.name.focus(); return; }
    this.set(p);
  }

  /** Show who the exam is for (null: nobody yet, the form is open). */
  set(patient, { quiet = false } = {}) {
    this.patient = patient;
    if (patient) sessionStorage.setItem(KEY, JSON.stringify(patient)); else sessionStorage.removeItem(KEY);
    const { banner, form, change, id, name, exam } = this.els;
    banner.dataset.set = String(Boolean(patient));
    banner.textContent = patient
      ? `Patient: ${patient.display_name} · ID ${patient.patient_id}${patient.exam ? ` · ${patient.exam}` : ""}`
      : "No patient entered: enter who this exam is for before Run.";
    form.hidden = Boolean(patient); change.hidden = !patient;
    if (patient) { id.value = patient.patient_id; name.value = patient.display_name; exam.value = patient.exam || ""; }
    if (!quiet) this.onChange(patient);
  }

  edit() { this.els.form.hidden = false; this.els.change.hidden = true; this.els.id.focus(); }

  /** Ask for the patient (Run pressed with none): the form opens with focus on the identifier. */
  ask() { this.edit(); }
}
