// The console's wiring: log-in, status banner, request → route → plan or answer, execution with its
// event stream, live controls and the report. Every refusal of the API is shown in #error in words.

import { api, ApiError, auth, CONTROL_APIS, sessionEvents } from "./api.js";
import { ForcePlot } from "./forceplot.js";
import { LiveFrame } from "./frames.js";
import { PlanGraph } from "./graph.js";
import { Mic } from "./mic.js";
import { PatientBanner } from "./patient.js";
import { showReport } from "./report.js";
import { keepEstopInReach } from "./reach.js";
import { StopListener } from "./stoplisten.js";
import { callText, departmentWords, intentWords, organWords, stepWords } from "./words.js";

const $ = (id) => document.getElementById(id);
const STATUS_POLL_MS = 2000;
const FORCE_STEP_N = 0.5;
const FINAL = new Set(["completed", "failed", "interrupted", "estop", "skipped", "rejected"]);
//: Controls that act at once from free text or voice: they stop or ease the probe. Anything that starts or
//: presses harder waits for a person's "yes" (docs/console.md, "Nothing moves without a yes").
const STOP_DIRECTION = new Set(["interrupt", "decrease_force", "estop"]);
//: Below this router confidence the question before a run says the reading was unsure.
const UNSURE_ROUTE = 0.8;

const state = { robot: null, plan: null, session: null, events: null, lastTcp: null, segFrameId: null,
  segOutline: null, segOrgan: null, latched: false, pending: null, defaultRobot: "robot-1", examSetpoint: null,
  holdingN: null };
let graph, plot, live, patient, listener;

function showError(message) { const e = $("error"); e.textContent = message; e.hidden = false; log(`error: ${message}`); }
function clearError() { $("error").hidden = true; $("error").textContent = ""; }

function log(text) {
  const li = document.createElement("li");
  li.textContent = `${new Date().toLocaleTimeString()}  ${text}`;
  $("log").prepend(li);
  while ($("log").children.length > 200) $("log").lastChild.remove();
}

function pill(id, text, st) { const p = $(id); p.textContent = text; p.dataset.state = st; }

/** The controls a pressed button's focus moves to when it disables itself (focus never falls to the top). */
const FOCUS_NEXT = ["continue", "interrupt", "request-text"];

function setSession(status) {
  const focused = document.activeElement;
  const s = $("session-status");
  s.textContent = status; s.dataset.status = status;
  // A pause holds the probe where it is, pressing at the exam's set-point: say at how much.
  $("session-hold").textContent = status === "paused" && state.holdingN !== null ? `holding at ${state.holdingN.toFixed(1)} N` : "";
  const active = state.session && !FINAL.has(status);
  $("interrupt").disabled = !active || status === "paused";
  $("continue").disabled = !active || status !== "paused";
  // Pressing harder on a held probe surprises the patient and the screen says "paused": resume first.
  // Easing off stays open while paused (the safe direction).
  $("force-up").disabled = !active || status === "paused"; $("force-down").disabled = !active;
  updateRun();
  if (focused && focused.disabled) FOCUS_NEXT.map($).find((el) => !el.disabled)?.focus();
}

function sessionActive() { return Boolean(state.session) && !FINAL.has($("session-status").dataset.status); }

/** Run is offered only for a valid plan, with no session running and no e-stop latched. */
function updateRun() {
  $("execute").disabled = !state.plan || !state.plan.valid || !state.plan.steps.length || state.latched || sessionActive();
}

// ------------------------------------------------------------------ confirmation before motion
/** Ask before anything that moves the probe; `action` runs only on the "yes" press. */
function confirmThen(question, detail, yesLabel, action) {
  state.pending = action;
  $("confirm-text").textContent = question;
  $("confirm-detail").textContent = detail;
  $("confirm-yes").textContent = yesLabel;
  $("confirm").hidden = false;
  $("confirm-yes").focus();
}

function closeConfirm() { state.pending = null; $("confirm").hidden = true; }

function onConfirm(yes) {
  const action = state.pending;
  closeConfirm();
  if (yes && action) action(); else log("cancelled: nothing was sent to the robot");
  $("request-text").focus();
}

/** The plan in words: organ and side, probe, where the report goes. */
function describePlan(plan) {
  const args = Object.assign({}, ...plan.steps.map((s) => s.args));
  const parts = [args.organ ? `Scan the ${organWords(args)}` : `Run ${plan.steps.length} steps`];
  if (args.probe) parts.push(`with the ${args.probe} probe`);
  if (args.department) parts.push(`and report to ${departmentWords(args.department)}`);
  return parts.join(" ");
}

/** Text for people, and beside it (shown with "Details") the same thing as an engineer reads it. */
function withDetail(plain, detail) {
  const span = document.createElement("span");
  span.className = "eng";
  span.textContent = ` ${detail}`;
  const frag = document.createDocumentFragment();
  frag.append(plain, span);
  return frag;
}

// ------------------------------------------------------------------ status banner
async function pollStatus() {
  try {
    const h = await api("/health");
    pill("server-status", `server ${h.status} · ${h.model}`, h.status === "ok" ? "ok" : "warn");
    pill("redis-status", h.redis ? "Redis ok" : "Redis DOWN", h.redis ? "ok" : "bad");
  } catch (err) {
    pill("server-status", "server unreachable", "bad");
    pill("redis-status", "Redis ?", "unknown");
  }
  if (!auth.token) return;
  try {
    const r = await api(`/robots/${encodeURIComponent(state.robot)}/status`);
    state.latched = Boolean(r.estop_latched);
    state.examSetpoint = r.exam_setpoint_n ?? null;
    showStopPanel(r);
    updateRun();
    if (!state.session && r.latest_session_id) await rejoin(r);
    if (r.estop_latched) pill("robot-status", `${r.robot_id}: E-STOP latched`, "bad");
    else if (r.online) pill("robot-status", `${r.robot_id} online`, "ok");
    else pill("robot-status", `${r.robot_id} OFFLINE${r.heartbeat_age_s === null ? "" : ` (last beat ${Math.round(r.heartbeat_age_s)} s ago)`}`, "bad");
  } catch (err) {
    if (err instanceof ApiError && err.status === 401) { logout("Your token was refused: log in again."); return; }
    pill("robot-status", err instanceof ApiError && err.status === 503 ? "robot link down (Redis)" : "robot ?", "bad");
  }
}

/** While the robot is latched: what the probe is doing, who must act and how; gone (with the old error
 *  and the frozen readouts) once a person at the robot has reset it. */
function showStopPanel(r) {
  const panel = $("stop-panel");
  if (!r.estop_latched) {
    if (!panel.hidden) {
      panel.hidden = true;
      clearError();
      clearReadouts();
      log(`${r.robot_id}: the stop was reset at the robot`);
    }
    return;
  }
  const lifted = /^protective stop/i.test(r.estop_reason || "");
  $("stop-what").textContent = `${r.robot_id} is stopped (${r.estop_reason}). ${lifted
    ? "The probe was lifted off the patient."
    : "The arm halted where it was: the probe may still be touching the patient. Stay with the patient and keep them still."}`;
  const how = $("stop-how");
  how.replaceChildren("To go on, a person at the robot checks the patient and the arm, then runs on the robot PC: ");
  const cmd = document.createElement("code");
  cmd.textContent = "uspilot agent --reset-estop --operator YOUR-NAME";
  how.append(cmd, ". Run stays disabled until then.");
  if (panel.hidden) { panel.hidden = false; log(`${r.robot_id} STOPPED: ${r.estop_reason}`); }
}

/** Speed and force readouts that no longer describe the robot (a session ended, a stop was reset). */
function clearReadouts() {
  $("tcp-speed").textContent = "–"; delete $("tcp-speed").dataset.value;
  $("force-now").textContent = "";
}

// ------------------------------------------------------------------ log-in
async function login(token, robot) {
  auth.save(token, robot);
  state.robot = robot;
  try {
    await api(`/robots/${encodeURIComponent(robot)}/status`);
  } catch (err) {
    if (err instanceof ApiError && (err.status === 401 || err.status === 403)) { logout(err.message); return; }
    showError(err.message); // logged in; the robot link has a problem the banner keeps showing
  }
  $("login").hidden = true; $("app").hidden = false; $("logout").hidden = false;
  pill("who", `logged in · robot ${robot}`, "ok");
  listener.resume();
  pollStatus();
}

/** After a reload (or a log-in on another console) the robot may be scanning: find its latest session
 *  and, if it has not ended, follow it again. The event stream replays the session's past events, so the
 *  graph catches up; the agent's heartbeat says whether the scan is held (paused). */
async function rejoin(robotStatus) {
  const id = robotStatus.latest_session_id;
  if (state.rejoinTried === id) return;
  state.rejoinTried = id;
  try {
    const st = await api(`/sessions/${encodeURIComponent(id)}`);
    if (FINAL.has(st.status) || !st.plan || state.session) return;
    showPlan({ ...st.plan, valid: true, violations: [] });
    if (st.patient) patient.set(st.patient, { quiet: true });
    follow({ session_id: st.session_id, robot_id: st.robot_id, events_url: `/sessions/${encodeURIComponent(id)}/events` });
    if (robotStatus.agent_state === "held") setSession("paused");
    log(`rejoined the running session ${id}`);
  } catch (err) {
    if (!(err instanceof ApiError && err.status === 404)) showError(err.message);
  }
}

function logout(message) {
  if (listener) listener.teardown();
  auth.clear();
  if (state.events) state.events.close();
  state.events = null; state.session = null; state.rejoinTried = null;
  $("app").hidden = true; $("login").hidden = false; $("logout").hidden = true;
  pill("who", "", "unknown");
  if (message) showError(message);
}

// ------------------------------------------------------------------ request → route → plan / answer
function showRoute(out) {
  const conf = Math.max(...Object.values(out.scores || { x: 0 }));
  $("route").hidden = false;
  $("route-intent").textContent = intentWords(out.intent);
  $("route-intent").dataset.intent = out.intent;
  $("route-confidence").textContent = `(sure: ${(100 * conf).toFixed(0)}%)`;
  $("route-confidence").dataset.value = conf.toFixed(3);
  $("route-method").textContent = `(${out.route_method || out.method})`;
  $("route-bar").style.width = `${(100 * conf).toFixed(0)}%`;
}

function clearPlan() {
  state.plan = null;
  graph.draw([], []);
  $("plan-steps").replaceChildren();
  $("plan-verdict").textContent = "";
  closeConfirm();
  updateRun();
}

function showPlan(plan) {
  state.plan = plan;
  graph.draw(plan.steps, plan.edges);
  $("plan-steps").replaceChildren(...plan.steps.map((s) => {
    const li = document.createElement("li");
    li.append(withDetail(stepWords(s), callText(s)));
    return li;
  }));
  $("plan-verdict").replaceChildren(plan.valid
    ? withDetail("checked: every step is one the robot allows", `(valid on the graph · ${plan.planner})`)
    : `Cannot run: ${plan.violations.map((v) => v.message).join("; ")}`);
  updateRun();
}

/** An answer with the passages it quotes (id, title, licence), or a referral / emergency advice. */
function showAnswer(ans) {
  const box = $("answer");
  const text = document.createElement("p");
  text.textContent = ans.text;
  box.replaceChildren(text);
  box.classList.toggle("emergency", Boolean(ans.emergency));
  if (ans.sources && ans.sources.length) {
    const list = document.createElement("ul");
    list.className = "sources";
    list.replaceChildren(...ans.sources.map((s) => {
      const li = document.createElement("li");
      li.textContent = `Source: ${s.title} (${s.source}, ${s.licence}${s.url ? `, ${s.url}` : ""}) [${s.id}]`;
      return li;
    }));
    box.append(list);
  }
  box.hidden = false;
}

async function submit(text) {
  clearError();
  closeConfirm();
  $("answer").hidden = true;
  $("send").disabled = true;
  log(`request: ${text}`);
  try {
    const out = await api("/plan", { method: "POST", body: { text, robot_id: state.robot } });
    showRoute(out);
    // An answer, a question back or a refusal leaves no runnable plan behind (a running session keeps its graph).
    const multiStep = out.intent === "robot" && out.valid && out.steps.length > 1 && !out.emergency;
    if (!multiStep && !sessionActive()) clearPlan();
    if (out.emergency) {
      // The server has already sent the interrupt; say what to do, loudly, and show no plan to run.
      showAnswer({ text: out.advice, sources: [], emergency: true });
      log("EMERGENCY words: the robot was told to interrupt");
    } else if (out.intent === "unsure") {
      $("answer").hidden = false;
      $("answer").textContent = "Not sure what you mean: please rephrase.";
    } else if (out.intent !== "robot") {
      const ans = await api("/answer", { method: "POST", body: { text } });
      showAnswer(ans);
      log(`answer (${ans.refusal ? `referred: ${ans.refusal}` : `${ans.sources.length} source(s)`})`);
    } else if (out.valid && out.steps.length === 1 && out.steps[0].api in CONTROL_APIS) {
      const s = out.steps[0];
      const action = CONTROL_APIS[s.api];
      if (STOP_DIRECTION.has(action)) await control(action, s.args.delta_n);
      else if (action === "continue") {
        confirmThen("Resume the paused scan?", `You said: “${text}”. The probe will move again.`, "Yes, resume",
          () => control("continue"));
      } else {
        const n = s.args.delta_n ?? FORCE_STEP_N;
        confirmThen(`Press harder by ${n} N?`, `You said: “${text}”.`, "Yes, press harder", () => control(action, n));
      }
    } else {
      showPlan(out);
    }
  } catch (err) {
    showError(err.message);
  } finally {
    $("send").disabled = false;
    if (document.activeElement === document.body) $("request-text").focus();
  }
}

// ------------------------------------------------------------------ execution
function askToRun() {
  if (!state.plan) return;
  const who = patient.current;
  if (!who) {
    showError("Who is this exam for? Enter the patient's ID and name first: the report is signed for them.");
    patient.ask();
    return;
  }
  const plan = state.plan;
  const sure = Number($("route-confidence").dataset.value || 1);
  const doubt = sure < UNSURE_ROUTE ? `I was only ${(100 * sure).toFixed(0)} % sure this was a request to scan: read the steps first. ` : "";
  const force = state.examSetpoint ? ` The probe will press at ${state.examSetpoint.toFixed(1)} N (every exam starts there).` : "";
  confirmThen(`${describePlan(plan)} for ${who.display_name} (ID ${who.patient_id}) on ${state.robot}. Is the patient ready?`,
    `${doubt}Lying in position, gel on the skin, told the probe will touch them.${force} The robot starts when you press Yes.`,
    "Yes, start the scan", execute);
}

async function execute() {
  clearError();
  $("execute").disabled = true;
  try {
    const session = await api("/execute", { method: "POST",
      body: { plan_id: state.plan.plan_id, robot_id: state.robot, patient: patient.current } });
    follow(session);
  } catch (err) {
    showError(err.message);
    $("execute").disabled = false;
  }
}

function follow(session) {
  if (state.events) state.events.close();
  state.session = session; state.lastTcp = null; state.segFrameId = null; state.holdingN = null;
  clearReadouts();
  $("session-id").textContent = session.session_id;
  $("report-panel").hidden = true;
  plot.reset();
  graph.draw(state.plan.steps, state.plan.edges);
  setSession("queued");
  log(`session ${session.session_id} on ${session.robot_id}`);
  live.follow(session.session_id);
  const es = sessionEvents(session.events_url);
  state.events = es;
  es.addEventListener("step", (e) => onStep(JSON.parse(e.data)));
  es.addEventListener("telemetry", (e) => onTelemetry(JSON.parse(e.data)));
  es.addEventListener("end", (e) => onEnd(JSON.parse(e.data)));
  es.addEventListener("timeout", () => { showError("The event stream ended before the robot finished."); es.close(); });
  es.onerror = () => { if (es.readyState === EventSource.CLOSED && state.events === es) showError("The event stream was refused or closed (token, or server down)."); };
}

function onStep(ev) {
  graph.setStatus(ev.step_index, ev.status);
  const cur = $("session-status").dataset.status;
  if (ev.status === "started" && cur !== "paused") setSession("running");
  log(`step ${ev.step_index + 1} ${ev.api}: ${ev.status}${ev.detail ? ` — ${ev.detail}` : ""}`);
  if (ev.api === "segment_organ" && ev.status === "completed" && ev.result.contour) {
    state.segFrameId = ev.result.frame_id; state.segOutline = ev.result.contour; state.segOrgan = ev.result.organ;
    live.setOverlay(ev.result.contour, `${ev.result.organ} · Dice ${ev.result.dice}`, ev.step_index);
    $("overlay-organ").replaceChildren(withDetail(`${organWords({ organ: ev.result.organ })} outlined (${ev.result.area_mm2} mm²)`,
      `(Dice ${ev.result.dice} against the simulator's truth)`));
  }
}

function onTelemetry(ev) {
  plot.add(ev.samples && ev.samples.length ? ev.samples : [[ev.t, ev.force_n, ev.setpoint_n]]);
  $("plot-points").textContent = String(plot.points.length);
  $("force-plot").dataset.points = String(plot.points.length);
  $("force-now").textContent = `now ${ev.force_n.toFixed(2)} N / set-point ${ev.setpoint_n.toFixed(2)} N`;
  if (ev.setpoint_n > 0) state.holdingN = ev.setpoint_n;
  if (state.lastTcp && ev.t > state.lastTcp.t) {
    const [a, b] = [state.lastTcp.p, ev.tcp_position];
    const mm = 1000 * Math.hypot(b[0] - a[0], b[1] - a[1], b[2] - a[2]);
    const speed = mm / (ev.t - state.lastTcp.t);
    $("tcp-speed").textContent = speed.toFixed(1);
    $("tcp-speed").dataset.value = speed.toFixed(3);
  }
  state.lastTcp = { t: ev.t, p: ev.tcp_position };
}

async function onEnd(outcome) {
  state.events.close(); state.events = null;
  live.finish();
  graph.clearRunning();
  setSession(outcome.status || "completed");
  clearReadouts();
  log(`session ended: ${outcome.status}${outcome.reason ? ` — ${outcome.reason}` : ""}`);
  updateRun();
  try {
    showReport(await api(`/sessions/${state.session.session_id}/report`), outline());
    log("report drafted: read it, then sign it to send it");
  } catch (err) {
    if (!(err instanceof ApiError && err.status === 404)) showError(err.message);
  }
}

function outline() { return state.segFrameId ? { frameId: state.segFrameId, points: state.segOutline, organ: state.segOrgan } : null; }

/** The operator's signature: only now does the report go to the department (with the patient and signer). */
async function signReport() {
  clearError();
  if (!state.session) return;
  $("report-sign").disabled = true;
  try {
    const body = { note: $("report-note").value.trim() };
    if (patient.current) body.patient = patient.current;
    const rep = await api(`/sessions/${state.session.session_id}/report/sign`, { method: "POST", body });
    showReport(rep, outline());
    log(`report signed by ${rep.signed_by} and sent to ${rep.department}`);
    $("report-state").focus();
  } catch (err) {
    showError(err.message);
  } finally {
    $("report-sign").disabled = false;
  }
}

/** The e-stop works before log-in too (the server's auth.anonymous_estop): a stop is never harder than a start. */
async function estop() {
  const robot = state.robot || $("robot-id").value.trim() || state.defaultRobot;
  try {
    await api(`/robots/${encodeURIComponent(robot)}/estop`, { method: "POST", body: { reason: "console e-stop" } });
    log(`E-STOP sent to ${robot}`);
    $("estop").dataset.sent = String(Number($("estop").dataset.sent || 0) + 1);
  } catch (err) {
    showError(`The e-stop was NOT accepted — use the robot's own e-stop. ${err.message}`);
  }
}

async function control(action, deltaN) {
  clearError();
  try {
    const body = { action, reason: "console" };
    if (deltaN !== undefined && deltaN !== null) body.delta_n = deltaN;
    await api(`/robots/${encodeURIComponent(state.robot)}/control`, { method: "POST", body });
    log(`control sent: ${action}${deltaN ? ` ${deltaN} N` : ""}`);
    if (state.session && !FINAL.has($("session-status").dataset.status)) {
      if (action === "interrupt") setSession("paused");
      if (action === "continue") setSession("running");
    }
  } catch (err) {
    showError(err.message);
  }
}

// ------------------------------------------------------------------ start-up
async function start() {
  graph = new PlanGraph($("plan-graph"));
  plot = new ForcePlot($("force-plot"), { onFps: (fps) => { $("plot-fps").textContent = fps.toFixed(0); $("plot-fps").dataset.value = fps.toFixed(1); } });
  live = new LiveFrame($("us-frame"), $("frame-id"));
  patient = new PatientBanner({ banner: $("patient-banner"), change: $("patient-change"), form: $("patient-form"),
    id: $("patient-id"), name: $("patient-name"), exam: $("patient-exam") },
  { onChange: (p) => { clearError(); log(`patient: ${p.display_name} (${p.patient_id})`); $("request-text").focus(); }, onError: showError });
  $("report-sign-form").addEventListener("submit", (e) => { e.preventDefault(); signReport(); });
  listener = new StopListener($("stop-listen"), { robot: () => state.robot,
    onStop: (m) => {
      log(`SPOKEN STOP heard (sure: ${Math.round(100 * m.probability)} %): the robot was told to interrupt`);
      if (state.session && !FINAL.has($("session-status").dataset.status)) setSession("paused");
    },
    onError: showError, onState: (st) => log(`spoken stop: ${st}`) });
  keepEstopInReach($("estop"));
  // A spoken request goes into the box and is planned at once: stops act, anything that moves asks first.
  new Mic($("mic"), { onText: (t) => { $("request-text").value = t; submit(t); }, onError: showError });
  $("estop").addEventListener("click", estop);
  $("details-toggle").addEventListener("change", (e) => document.body.classList.toggle("details", e.target.checked));
  let config = { default_robot_id: "robot-1" };
  try { config = await api("/console/config.json"); } catch (err) { showError(err.message); }
  state.defaultRobot = config.default_robot_id;
  $("robot-id").value = auth.robot || config.default_robot_id;
  $("login-form").addEventListener("submit", (e) => { e.preventDefault(); clearError(); login($("token").value.trim(), $("robot-id").value.trim()); });
  $("logout").addEventListener("click", () => logout());
  $("request-form").addEventListener("submit", (e) => {
    e.preventDefault();
    const text = $("request-text").value.trim();
    if (!text) { showError("Invalid request: type what you want first."); return; }
    submit(text);
  });
  $("execute").addEventListener("click", askToRun);
  $("confirm-yes").addEventListener("click", () => onConfirm(true));
  $("confirm-no").addEventListener("click", () => onConfirm(false));
  $("confirm").addEventListener("keydown", (e) => { if (e.key === "Escape") onConfirm(false); });
  $("interrupt").addEventListener("click", () => control("interrupt"));
  $("continue").addEventListener("click", () => control("continue"));
  $("force-up").addEventListener("click", () => control("increase_force", FORCE_STEP_N));
  $("force-down").addEventListener("click", () => control("decrease_force", FORCE_STEP_N));
  setInterval(pollStatus, STATUS_POLL_MS);
  if (auth.token) login(auth.token, $("robot-id").value); else { $("login").hidden = false; pollStatus(); }
  document.body.dataset.ready = "true";
}

start();
