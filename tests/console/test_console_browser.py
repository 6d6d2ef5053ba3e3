"""The web console in a real browser: Playwright drives Debian's Chromium against the real server (uvicorn
on a loopback port), the real robot agent on the MuJoCo cell (its own process) and the real Redis.

One scan, as an operator at the bedside would run it: log in with a bearer token, type the command, see
the route and the plan graph, run it, watch the running step light up and the force plot move, interrupt
(the probe stops), continue, see it finish and the report with its key frames; then the errors a person
must be able to read (a bad token, a robot that is offline). Screenshots go to artifacts/console/.
"""

from __future__ import annotations

import json
import os
import shutil
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from uuid import uuid4

import pytest
import redis
import uvicorn

from server.api.app import create_app
from server.security.auth import new_token
from server.settings import Settings
from tests.redis_keys import delete_prefix_at

pytestmark = pytest.mark.model

ROOT = Path(__file__).resolve().parents[2]
ARTIFACTS = Path(os.environ.get("USPILOT_TEST_ARTIFACTS", ROOT / "artifacts")) / "console"
ROBOT = "console-robot"
COMMAND = "Scan the patient's thyroid and send the report to endocrinology."
#: Chromium flags for a headless run in a container: no sandbox (root), no GPU, nothing phoned home.
CHROMIUM_ARGS = ["--no-sandbox", "--disable-gpu", "--disable-background-networking", "--disable-component-update",
                 "--disable-sync", "--no-first-run", "--disable-dev-shm-usage"]
START_S = 180.0   # server (model load) and agent (cell build) start-up on a loaded machine
STEP_S = 120.0    # any one wait of the flow
#: Below this the probe counts as standing still (the admittance loop holds the contact force, so the
#: tip breathes by a fraction of a millimetre).
STILL_MM_S = 2.0
#: Above this it is sweeping (the sweep moves the probe along the skin at ~10 mm/s).
MOVING_MM_S = 4.0
#: The live controls that act at once from typed words (they stop or ease off the probe).
STOP_DIRECTION = {"interrupt", "decrease_force", "estop"}


def chromium_path() -> str:
    path = os.environ.get("USPILOT_CHROMIUM") or shutil.which("chromium") or "/usr/bin/chromium"
    if not Path(path).exists():
        pytest.fail("Chromium is not installed (the browser tests drive Debian's chromium): run "
                    "`bash scripts/system_deps.sh` or `apt-get install chromium`, or set USPILOT_CHROMIUM")
    return path


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@dataclass
class Stack:
    url: str
    token: str
    prefix: str
    agent_log: Path


def console_settings(redis_url: str, prefix: str, token_spec: dict) -> Settings:
    return Settings(redis_url=redis_url, redis_prefix=prefix, llm={"torch_threads": 1}, log_format="text",
                    log_level="WARNING", auth={"tokens": [token_spec]}, execution={"default_robot_id": ROBOT},
                    audit={"outcome_poll_s": 0.5})


@contextmanager
def serving(settings: Settings) -> Iterator[str]:
    """The real app under uvicorn on a free loopback port, in a thread; yields its base URL."""
    port = _free_port()
    server = uvicorn.Server(uvicorn.Config(create_app(settings), host="127.0.0.1", port=port, log_level="warning",
                                           lifespan="on"))
    thread = threading.Thread(target=server.run, name=f"console-server-{port}", daemon=True)
    thread.start()
    try:
        deadline = time.monotonic() + START_S
        while not server.started:
            assert thread.is_alive(), "the server stopped during start-up"
            assert time.monotonic() < deadline, f"the server did not start within {START_S:.0f} s"
            time.sleep(0.2)
        yield f"http://127.0.0.1:{port}"
    finally:
        server.should_exit = True
        thread.join(timeout=30)


@pytest.fixture(scope="module")
def stack(redis_url: str, tmp_path_factory: pytest.TempPathFactory) -> Iterator[Stack]:
    """The server (a thread) and the agent on the sim (a process), under a prefix of their own."""
    prefix = f"uspilot-test-console-{uuid4().hex[:8]}"
    token, spec = new_token("console-operator", "operator")
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    (ARTIFACTS / "axe.jsonl").unlink(missing_ok=True)  # this run's findings only
    tmp = tmp_path_factory.mktemp("console")
    agent_log = tmp / "agent.log"
    env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl"), "USPILOT_AGENT_EXAM__OUTPUT_DIR":
           str(tmp / "exams")}
    agent = subprocess.Popen([sys.executable, "-m", "server.cli", "agent", "--robot-id", ROBOT, "--redis-url",
                              redis_url, "--prefix", prefix, "--log-level", "WARNING"],
                             env=env, stdout=agent_log.open("w"), stderr=subprocess.STDOUT, cwd=ROOT)
    try:
        with serving(console_settings(redis_url, prefix, spec.model_dump())) as url:
            yield Stack(url=url, token=token, prefix=prefix, agent_log=agent_log)
    finally:
        agent.terminate()
        try:
            agent.wait(timeout=20)
        except subprocess.TimeoutExpired:
            agent.kill()
            agent.wait(timeout=10)
        delete_prefix_at(redis_url, prefix)


@pytest.fixture(scope="module")
def playwright() -> Iterator:  # type: ignore[type-arg]
    """One Playwright driver for the module: its sync API runs an event loop on this thread, so a second
    ``sync_playwright()`` beside a live one is refused."""
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        yield p


@pytest.fixture(scope="module")
def page(stack: Stack, playwright) -> Iterator:  # type: ignore[no-untyped-def, type-arg]
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    console_lines: list[str] = []
    p = playwright
    with tempfile.TemporaryDirectory(prefix="uspilot-chromium-") as profile:
        context = p.chromium.launch_persistent_context(profile, executable_path=chromium_path(), headless=True,
                                                       args=CHROMIUM_ARGS, viewport={"width": 1280, "height": 1100})
        pg = context.new_page()
        pg.on("console", lambda m: console_lines.append(f"{m.type}: {m.text}"))
        pg.on("pageerror", lambda e: console_lines.append(f"pageerror: {e}"))
        # Nothing may be fetched from anywhere but the server itself (no CDN at run time).
        outside: list[str] = []
        pg.on("request", lambda req: None if req.url.startswith(("http://127.0.0.1:", "data:", "blob:"))
              else outside.append(req.url))
        pg.set_default_timeout(STEP_S * 1000)
        try:
            yield pg
        finally:
            (ARTIFACTS / "browser-console.log").write_text("\n".join(console_lines))
            context.close()
        assert not outside, f"the console fetched from outside the server: {outside}"
        assert not [line for line in console_lines if line.startswith("pageerror")], console_lines


def shot(page, name: str) -> None:  # type: ignore[no-untyped-def]
    page.screenshot(path=str(ARTIFACTS / f"{name}.png"), full_page=True)


def wait_js(page, expression: str, what: str, timeout_s: float = STEP_S) -> None:  # type: ignore[no-untyped-def]
    try:
        page.wait_for_function(expression, timeout=timeout_s * 1000, polling=200)
    except Exception as exc:
        shot(page, f"failed-{what.replace(' ', '-')}")
        log = page.locator("#log").inner_text()
        err = page.locator("#error").inner_text()
        raise AssertionError(f"{what}: not seen within {timeout_s:.0f} s. error box: {err!r}\nevents:\n{log}") from exc


def log_in(page, stack: Stack, token: str, robot: str = ROBOT) -> None:  # type: ignore[no-untyped-def]
    page.goto(stack.url + "/")
    page.wait_for_selector("body[data-ready='true']")
    if page.locator("#logout").is_visible():
        page.click("#logout")
    page.fill("#token", token)
    page.fill("#robot-id", robot)
    page.click("#login-form button[type=submit]")


#: Made up for the tests: the project holds no patient data.
PATIENT = {"patient_id": "TEST-0042", "display_name": "Test Patient Q", "exam": "thyroid ultrasound"}


def set_patient(page) -> None:  # type: ignore[no-untyped-def]
    """Enter the (made-up) patient the exam is for, unless the banner already names one."""
    if page.get_attribute("#patient-banner", "data-set") == "true":
        return
    if page.locator("#patient-change").is_visible():
        page.click("#patient-change")
    page.fill("#patient-id", PATIENT["patient_id"])
    page.fill("#patient-name", PATIENT["display_name"])
    page.fill("#patient-exam", PATIENT["exam"])
    page.click("#patient-set")
    page.wait_for_selector("#patient-banner[data-set='true']")


def plan_and_run(page, what: str) -> None:  # type: ignore[no-untyped-def]
    """Type the scan command, wait for its plan, press run and say yes (the error cases check what follows)."""
    set_patient(page)
    page.fill("#request-text", COMMAND)
    page.click("#send")
    wait_js(page, "!document.getElementById('execute').disabled", what)
    page.click("#execute")
    page.wait_for_selector("#confirm:not([hidden])")
    page.click("#confirm-yes")


AXE_JS = ROOT / "tests" / "console" / "a11y" / "node_modules" / "axe-core" / "axe.min.js"
#: axe-core impacts that fail a test (WCAG A/AA rules; "moderate" and "minor" are recorded, not failed).
AXE_FAILING = {"serious", "critical"}


def accessible(page, where: str) -> None:  # type: ignore[no-untyped-def]
    """axe-core (injected from the test-only npm package, nothing fetched) finds no serious or critical
    violation on the screen as it is now; every finding is kept in artifacts/console/axe.jsonl."""
    if not AXE_JS.is_file():
        pytest.fail(f"axe-core is not installed at {AXE_JS}: run `bash scripts/system_deps.sh`")
    page.add_script_tag(path=str(AXE_JS))
    found = page.evaluate("""async () => (await axe.run(document, {resultTypes: ['violations']})).violations
        .map(v => ({id: v.id, impact: v.impact, help: v.help, nodes: v.nodes.map(n => n.target.join(' '))}))""")
    with (ARTIFACTS / "axe.jsonl").open("a") as out:
        out.write(json.dumps({"where": where, "violations": found}) + "\n")
    failing = [v for v in found if v["impact"] in AXE_FAILING]
    assert not failing, f"accessibility violations ({where}): {failing}"


#: True when the e-stop is wholly inside the viewport and is the element under its own centre (nothing covers it).
ESTOP_IN_REACH = """(() => { const b = document.getElementById('estop'); const r = b.getBoundingClientRect();
  const inside = r.top >= 0 && r.left >= 0 && r.bottom <= innerHeight && r.right <= innerWidth && r.height > 30;
  return inside && document.elementFromPoint((r.left + r.right) / 2, (r.top + r.bottom) / 2)?.closest('#estop') === b; })()"""


def assert_estop_in_reach(page, where: str) -> None:  # type: ignore[no-untyped-def]
    for scroll in ("0", "document.body.scrollHeight"):
        page.evaluate(f"window.scrollTo(0, {scroll})")
        assert page.evaluate(ESTOP_IN_REACH), f"the e-stop is not in reach ({where}, scrolled to {scroll})"
    page.evaluate("window.scrollTo(0, 0)")


def stream_entries(redis_url: str, key: str) -> list:  # type: ignore[type-arg]
    from shared.streams import decode_entry

    return [decode_entry(f) for _i, f in redis.Redis.from_url(redis_url).xrange(key)]


@contextmanager
def browser_page(playwright, width: int, height: int, microphone: Path | None = None) -> Iterator:  # type: ignore[no-untyped-def, type-arg]
    """A fresh Chromium page of the given viewport; page errors fail the test that opened it. With
    ``microphone``, Chromium's fake capture device plays that WAV (looped) to the page."""
    errors: list[str] = []
    args, extra = CHROMIUM_ARGS, {}
    if microphone is not None:
        args = CHROMIUM_ARGS + ["--use-fake-ui-for-media-stream", "--use-fake-device-for-media-stream",
                                f"--use-file-for-fake-audio-capture={microphone}"]
        extra = {"permissions": ["microphone"]}
    with tempfile.TemporaryDirectory(prefix="uspilot-chromium-") as profile:
        context = playwright.chromium.launch_persistent_context(profile, executable_path=chromium_path(), headless=True,
                                                                args=args, viewport={"width": width, "height": height},
                                                                **extra)
        try:
            pg = context.new_page()
            pg.on("pageerror", lambda e: errors.append(str(e)))
            pg.set_default_timeout(STEP_S * 1000)
            yield pg
        finally:
            context.close()
    assert not errors, errors


def test_a_scan_from_the_console(page, stack: Stack, redis_url: str) -> None:  # type: ignore[no-untyped-def]
    log_in(page, stack, stack.token)
    page.wait_for_selector("#app:not([hidden])")
    wait_js(page, "document.getElementById('redis-status').dataset.state === 'ok'", "Redis ok in the banner")
    wait_js(page, "document.getElementById('robot-status').dataset.state === 'ok'", "the robot online",
            timeout_s=START_S)

    # Type the command: route with its confidence, then the plan as a graph of API nodes and edges.
    page.fill("#request-text", COMMAND)
    page.click("#send")
    wait_js(page, "document.querySelectorAll('#plan-graph .node').length > 0", "the plan graph")
    assert page.get_attribute("#route-intent", "data-intent") == "robot"
    assert float(page.get_attribute("#route-confidence", "data-value")) > 0.5
    apis = page.eval_on_selector_all("#plan-graph .node", "ns => ns.map(n => n.dataset.api)")
    assert "execute_robot" in apis and "publish_report" in apis, apis
    edges = page.eval_on_selector_all("#plan-graph .edge", "es => es.length")
    assert edges >= len(apis) - 1
    # Plain words for people; the API calls, methods and ids only under "Details".
    assert "checked" in page.inner_text("#plan-verdict") and "valid on the graph" not in page.inner_text("#plan-verdict")
    steps = page.inner_text("#plan-steps")
    assert "Mount the linear probe" in steps and "Find the thyroid" in steps and "endocrinology" in steps, steps
    assert "change_probe" not in steps and "llmeg" not in page.inner_text("#plan-panel")
    page.check("#details-toggle")
    assert "change_probe(probe=linear)" in page.inner_text("#plan-steps")
    assert "valid on the graph" in page.inner_text("#plan-verdict")
    shot(page, "1-plan-details")
    page.uncheck("#details-toggle")
    accessible(page, "a plan on screen")
    shot(page, "1-plan")

    # Run with no patient entered: it asks who the exam is for, and nothing is sent.
    assert page.get_attribute("#patient-banner", "data-set") == "false"
    page.click("#execute")
    wait_js(page, "document.getElementById('error').textContent.includes('Who is this exam for')", "the patient asked for")
    assert page.evaluate("document.activeElement.id") == "patient-id" and page.locator("#confirm").is_hidden()
    assert page.inner_text("#session-status") == "none"
    set_patient(page)
    assert "Test Patient Q" in page.inner_text("#patient-banner") and "TEST-0042" in page.inner_text("#patient-banner")

    # The e-stop is one Tab away from every control on screen, and the next Tab goes on in the normal order.
    reach = page.evaluate("""() => {
      const sel = "button, input, textarea, select, a[href], [tabindex]:not([tabindex='-1'])";
      return [...document.querySelectorAll(sel)].filter(el => !el.disabled && el.offsetParent !== null
        && el.tabIndex >= 0 && el.id !== 'estop').map(el => el.id).filter(Boolean); }""")
    assert len(reach) >= 8, reach
    for control_id in reach:
        page.focus(f"#{control_id}")
        page.keyboard.press("Tab")
        assert page.evaluate("document.activeElement.id") == "estop", f"Tab from #{control_id} did not reach the e-stop"
        page.keyboard.press("Tab")
        assert page.evaluate("document.activeElement.id") not in ("estop", control_id), f"stuck after #{control_id}"
    page.focus("#request-text")

    # Run it: nothing moves on the press alone; the plan is put in words, with the patient and the force,
    # and waits for a yes.
    page.click("#execute")
    page.wait_for_selector("#confirm:not([hidden])")
    assert "thyroid" in page.inner_text("#confirm-text") and "patient ready" in page.inner_text("#confirm-text")
    assert "Test Patient Q (ID TEST-0042)" in page.inner_text("#confirm-text")
    assert "press at 5.0 N" in page.inner_text("#confirm-detail"), page.inner_text("#confirm-detail")
    time.sleep(1.0)
    assert page.inner_text("#session-status") == "none", "a session started before the yes"
    accessible(page, "asking before the run")
    shot(page, "1b-confirm-run")
    # Yes: the running step is highlighted live and the force plot moves against the set-point.
    page.click("#confirm-yes")
    wait_js(page, "!!document.querySelector(\"#plan-graph .node.running[data-api='execute_robot']\")",
            "execute_robot highlighted as the running step")
    wait_js(page, "Number(document.getElementById('force-plot').dataset.points || 0) > 50 && "
            "parseFloat(document.getElementById('force-now').textContent.split('now ')[1]) > 2",
            "the force plot moving with the probe on the skin")
    wait_js(page, "Number(document.getElementById('us-frame').dataset.frames || 0) >= 3", "live ultrasound frames")
    wait_js(page, f"parseFloat(document.getElementById('tcp-speed').dataset.value) > {MOVING_MM_S}",
            "the probe sweeping along the skin")
    assert page.eval_on_selector_all("#plan-graph .node[data-status='completed']", "ns => ns.length") >= 2
    fps = float(page.get_attribute("#plot-fps", "data-value") or 0)
    assert fps >= 20, f"the force plot redraws at {fps:.0f} frames/s"
    assert_estop_in_reach(page, "while scanning")
    accessible(page, "scanning")
    assert page.is_disabled("#execute"), "Run is offered again while the scan runs"
    shot(page, "2-scanning")

    # Interrupt: the session pauses and the probe stands still (telemetry keeps coming, the TCP does not move).
    page.click("#interrupt")
    wait_js(page, "document.getElementById('session-status').dataset.status === 'paused'", "status paused")
    points = int(page.get_attribute("#force-plot", "data-points"))
    wait_js(page, f"Number(document.getElementById('force-plot').dataset.points) > {points + 20} && "
            f"parseFloat(document.getElementById('tcp-speed').dataset.value) < {STILL_MM_S}",
            "the probe standing still while interrupted", timeout_s=30)
    assert page.get_attribute("#plan-graph .node[data-api='execute_robot']", "data-status") == "started"
    assert page.is_enabled("#continue") and not page.is_enabled("#interrupt")
    assert page.evaluate("document.activeElement.id") == "continue", "focus fell off the pressed Interrupt"
    assert page.is_disabled("#force-up") and page.is_enabled("#force-down"), "press harder offered while paused"
    assert "holding at 5.0 N" in page.inner_text("#session-hold"), page.inner_text("#session-hold")
    shot(page, "3-interrupted")

    # A reload mid-scan: the page finds the robot's session again, still paused, its graph caught up.
    t0 = time.monotonic()
    page.reload()
    wait_js(page, "document.getElementById('session-status').dataset.status === 'paused' && "
            "document.querySelector(\"#plan-graph .node[data-api='execute_robot']\")?.dataset.status === 'started'",
            "the paused session found again after a reload", timeout_s=60)
    (ARTIFACTS / "reload-rejoin.txt").write_text(f"reload to the paused session on screen: {time.monotonic() - t0:.2f} s\n")
    assert page.is_enabled("#continue") and not page.is_enabled("#interrupt") and page.is_disabled("#execute")
    shot(page, "3b-after-reload")

    # Continue: it finishes, and the report shows with its key frames (the segmentation outlined).
    page.click("#continue")
    wait_js(page, "document.getElementById('session-status').dataset.status !== 'paused'", "status running again")
    wait_js(page, "['completed','failed','interrupted','estop','rejected'].includes("
            "document.getElementById('session-status').dataset.status)", "the end of the session", timeout_s=240)
    assert page.inner_text("#session-status") == "completed", page.locator("#log").inner_text()
    statuses = page.eval_on_selector_all("#plan-graph .node", "ns => ns.map(n => n.dataset.status)")
    assert statuses == ["completed"] * len(apis)
    wait_js(page, "!document.getElementById('report-panel').hidden", "the report")
    assert "endocrinology" in page.inner_text("#report-dept")
    assert page.eval_on_selector_all("#report-findings li", "ls => ls.length") >= 1
    # A draft, with the patient and what happened (the pause), sent nowhere until the operator signs it.
    assert page.get_attribute("#report-panel", "data-status") == "draft"
    assert "DRAFT" in page.inner_text("#report-state") and "Test Patient Q" in page.inner_text("#report-patient")
    happened = page.inner_text("#report-events")
    assert "paused by the operator" in happened and "resumed" in happened, happened
    wait_js(page, "Number(document.getElementById('report-frames').dataset.count || 0) >= 1", "report key frames")
    # The segmented key frame is the last live frame, drawn with the organ's outline over it.
    wait_js(page, "document.getElementById('us-frame').dataset.overlay === 'true'", "the segmentation outline")
    assert "outlined" in page.inner_text("#overlay-organ") and "Dice" in page.text_content("#overlay-organ")
    page.locator("#report-panel").scroll_into_view_if_needed()
    accessible(page, "the report")
    shot(page, "4-report")
    department = stream_entries(redis_url, f"{stack.prefix}:reports:endocrinology")
    assert not department, "a report reached the department before it was signed"
    page.fill("#report-note", "Images reviewed at the bedside.")
    page.click("#report-sign")
    wait_js(page, "document.getElementById('report-panel').dataset.status === 'signed'", "the report signed")
    assert "signed by console-operator" in page.inner_text("#report-state") and page.locator("#report-sign-form").is_hidden()
    sent = stream_entries(redis_url, f"{stack.prefix}:reports:endocrinology")
    assert [(e.signed_by, e.patient.patient_id, e.operator_note) for e in sent] == [
        ("console-operator", "TEST-0042", "Images reviewed at the bedside.")], sent
    accessible(page, "the signed report")
    shot(page, "4b-report-signed")


def test_errors_a_person_can_read(page, stack: Stack) -> None:  # type: ignore[no-untyped-def]
    # A token the server does not know: the log-in is refused in words.
    log_in(page, stack, "not-a-real-token")
    wait_js(page, "!document.getElementById('error').hidden", "the refusal of a bad token")
    assert "token is not valid" in page.inner_text("#error")
    assert page.locator("#login").is_visible()
    # A robot with no agent: the banner says offline, and running a plan on it says so too.
    log_in(page, stack, stack.token, robot="ghost-robot")
    wait_js(page, "document.getElementById('robot-status').textContent.includes('OFFLINE')", "robot offline banner")
    plan_and_run(page, "a plan to run")
    wait_js(page, "document.getElementById('error').textContent.startsWith('Robot offline')", "robot offline error")
    shot(page, "5-robot-offline")
    # An invalid request the server refuses (the live-control endpoint with a force step over its bound).
    status = page.evaluate("""async () => { const r = await fetch('/robots/ghost-robot/control', {method: 'POST',
        headers: {'Content-Type': 'application/json', Authorization: 'Bearer ' + sessionStorage.getItem('uspilot.token')},
        body: JSON.stringify({action: 'increase_force', delta_n: 50})}); return r.status; }""")
    assert status == 422
    # An invalid request typed in the box (the box's own 4,000-character bound lifted): the server's 413.
    page.evaluate("document.getElementById('request-text').removeAttribute('maxlength')")
    page.fill("#request-text", "scan the liver " * 300)
    page.click("#send")
    wait_js(page, "document.getElementById('error').textContent.startsWith('The request is too long')",
            "the too-long request refused")


def test_redis_down_is_shown_and_refuses_execution(page, stack: Stack) -> None:  # type: ignore[no-untyped-def]
    """A server whose Redis does not answer: the banner says so, planning still works (it needs no
    Redis), and running the plan is refused with the reason."""
    token, spec = new_token("console-operator", "operator")
    dead = f"redis://127.0.0.1:{_free_port()}/0"  # a port nothing listens on
    with serving(console_settings(dead, f"uspilot-test-console-{uuid4().hex[:8]}", spec.model_dump())) as url:
        log_in(page, Stack(url=url, token=token, prefix="", agent_log=stack.agent_log), token)
        wait_js(page, "document.getElementById('redis-status').textContent === 'Redis DOWN'", "Redis DOWN banner")
        wait_js(page, "document.getElementById('robot-status').textContent.includes('Redis')", "robot link down")
        plan_and_run(page, "a plan made without Redis")
        wait_js(page, "document.getElementById('error').textContent.startsWith('Redis is down')", "Redis down error")
        shot(page, "6-redis-down")


def test_the_microphone_button_turns_speech_into_a_request(stack: Stack, playwright, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    """The console's microphone in a real browser: Chromium's fake capture device plays a spoken
    "Hey Doctor, ..." (espeak-ng, made now); the page records it, the server transcribes it offline
    (POST /voice/transcribe) and the request box gets the command, which is then routed and planned."""
    import numpy as np

    from server.voice.audio import SAMPLE_RATE, read_wav, write_wav
    from server.voice.tts import synthesize

    speech = read_wav(synthesize("Hey Doctor, please scan my thyroid.", tmp_path / "spoken.wav", "en-us", 160))
    wav = tmp_path / "capture.wav"  # a second of silence on each side: the fake device loops the file
    write_wav(wav, np.concatenate([np.zeros(SAMPLE_RATE, np.int16), speech, np.zeros(SAMPLE_RATE, np.int16)]))
    record_s = len(speech) / SAMPLE_RATE + 1.5
    with browser_page(playwright, 1280, 1100, microphone=wav) as pg:
        log_in(pg, stack, stack.token)
        pg.wait_for_selector("#app:not([hidden])")
        pg.click("#mic")
        wait_js(pg, "document.getElementById('mic').dataset.recording === 'true'", "the microphone recording",
                timeout_s=20)
        time.sleep(record_s)
        pg.click("#mic")
        wait_js(pg, "document.getElementById('request-text').value.toLowerCase().includes('thyroid')",
                "the spoken request in the request box", timeout_s=90)
        assert "doctor" not in pg.input_value("#request-text").lower()  # the wake word is not the request
        wait_js(pg, "document.getElementById('route-intent').dataset.intent === 'robot'", "the spoken request routed")
        shot(pg, "7-spoken-request")


def test_nothing_moves_from_free_text_without_a_yes(stack: Stack, playwright, redis_url: str) -> None:  # type: ignore[no-untyped-def]
    """Typed words that would resume or press harder are asked about and sent only on "yes"; words that
    stop or ease off act at once; an answer leaves no plan to run. A robot with no agent: nothing moves."""
    from shared.streams import ControlEnvelope, StreamNames

    robot = f"bedside-{uuid4().hex[:6]}"
    control = StreamNames.for_robot(robot, prefix=stack.prefix).control

    def sent() -> list[str]:
        return [e.action for e in stream_entries(redis_url, control) if isinstance(e, ControlEnvelope)]

    def say(page, text: str) -> None:  # type: ignore[no-untyped-def]
        before = page.locator("#log li").count()
        page.fill("#request-text", text)
        page.click("#send")
        wait_js(page, f"document.querySelectorAll('#log li').length > {before + 1} || "
                "!document.getElementById('confirm').hidden", f"the reply to {text!r}")

    with browser_page(playwright, 1280, 800) as page:
        log_in(page, stack, stack.token, robot=robot)
        page.wait_for_selector("#app:not([hidden])")
        say(page, "ok carry on with the scan now")
        page.wait_for_selector("#confirm:not([hidden])")
        assert "Resume" in page.inner_text("#confirm-text"), page.inner_text("#confirm-text")
        assert page.evaluate("document.activeElement.id") == "confirm-yes"
        assert_estop_in_reach(page, "asking to resume")
        accessible(page, "asking to resume")
        shot(page, "8-confirm-resume")
        assert sent() == [], "a resume was sent before the yes"
        page.click("#confirm-no")
        assert page.locator("#confirm").is_hidden() and sent() == []
        say(page, "you can press a bit harder")
        page.wait_for_selector("#confirm:not([hidden])")
        assert "harder" in page.inner_text("#confirm-text") and sent() == []
        page.click("#confirm-yes")
        wait_js(page, "[...document.querySelectorAll('#log li')].some(li => li.textContent.includes('control sent: increase_force'))",
                "the force increase sent after yes")
        assert sent() == ["increase_force"]
        say(page, "stop")
        wait_js(page, "[...document.querySelectorAll('#log li')].filter(li => li.textContent.includes('control sent:')).length >= 2",
                "the stop sent at once")
        assert page.locator("#confirm").is_hidden() and len(sent()) == 2 and sent()[1] in STOP_DIRECTION, sent()
        # A scan plan, then a question: the answer leaves no plan on screen and nothing to run.
        page.fill("#request-text", COMMAND)
        page.click("#send")
        wait_js(page, "!document.getElementById('execute').disabled", "a plan to run")
        page.fill("#request-text", "what does the gel do?")
        page.click("#send")
        wait_js(page, "!document.getElementById('answer').hidden", "the answer")
        assert page.is_disabled("#execute") and page.locator("#plan-graph .node").count() == 0
        assert len(sent()) == 2


@pytest.mark.parametrize("width,height", [(1280, 800), (800, 1280)])
def test_the_estop_is_in_reach_and_works_before_log_in(stack: Stack, playwright, redis_url: str, width: int,  # type: ignore[no-untyped-def]
                                                       height: int) -> None:
    """Before log-in only the log-in form and the e-stop show; the e-stop is in the viewport at both sizes
    and, pressed with no token, stops a robot the server knows (it has a heartbeat): audited, on the
    robot's e-stop stream. For a robot the server does not know it says so, in words."""
    from shared.streams import ControlEnvelope, HeartbeatEnvelope, StreamNames, encode_entry

    robot = f"stop-{uuid4().hex[:6]}"
    names = StreamNames.for_robot(robot, prefix=stack.prefix)
    redis.Redis.from_url(redis_url).xadd(names.heartbeat, encode_entry(HeartbeatEnvelope(robot_id=robot, source="agent", seq=0)))
    with browser_page(playwright, width, height) as page:
        page.goto(stack.url + "/")
        page.wait_for_selector("body[data-ready='true']")
        assert page.locator("#login").is_visible() and page.locator("#app").is_hidden()
        assert_estop_in_reach(page, f"before log-in at {width}x{height}")
        accessible(page, f"the log-in at {width}x{height}")
        page.focus("#estop")
        ring = page.evaluate("getComputedStyle(document.getElementById('estop')).outlineWidth")
        assert float(ring.removesuffix("px")) >= 3, f"the e-stop's focus ring is {ring}"
        shot(page, f"9-before-login-{width}x{height}")
        page.fill("#robot-id", robot)
        page.click("#estop")
        wait_js(page, "Number(document.getElementById('estop').dataset.sent || 0) >= 1", "the e-stop accepted",
                timeout_s=30)
        stops = [e for e in stream_entries(redis_url, names.emergency) if isinstance(e, ControlEnvelope)]
        assert [e.action for e in stops] == ["estop"] and "no token" in stops[0].reason, stops
        page.fill("#robot-id", "nobody-knows-this-robot")
        page.click("#estop")
        wait_js(page, "document.getElementById('error').textContent.includes('NOT accepted')", "the refusal in words",
                timeout_s=30)
        assert "not known" in page.inner_text("#error")
        log_in(page, stack, stack.token, robot=robot)
        page.wait_for_selector("#app:not([hidden])")
        assert_estop_in_reach(page, f"logged in at {width}x{height}")
        shot(page, f"10-logged-in-{width}x{height}")


def test_a_latched_robot_shows_what_happened_and_how_to_recover(stack: Stack, playwright, redis_url: str) -> None:  # type: ignore[no-untyped-def]
    """The robot's latch (written by its agent; here by the test, for a robot with no agent) puts a stop
    panel on screen: what the probe is doing, who acts and the command, and Run stays disabled for a valid
    plan; once the latch is cleared the panel and the old error go and Run comes back."""
    from shared.latch import latch_record
    from shared.streams import HeartbeatEnvelope, StreamNames, encode_entry

    robot = f"latched-{uuid4().hex[:6]}"
    names = StreamNames.for_robot(robot, prefix=stack.prefix)
    r = redis.Redis.from_url(redis_url)
    r.xadd(names.heartbeat, encode_entry(HeartbeatEnvelope(robot_id=robot, source="agent", seq=0)))
    r.set(names.latch, latch_record("estop", "console e-stop"))
    try:
        with browser_page(playwright, 1280, 800) as page:
            log_in(page, stack, stack.token, robot=robot)
            page.wait_for_selector("#stop-panel:not([hidden])")
            what, how = page.inner_text("#stop-what"), page.inner_text("#stop-how")
            assert "may still be touching the patient" in what and "e-stop" in what, what
            assert "uspilot agent --reset-estop --operator" in how, how
            page.fill("#request-text", COMMAND)
            page.click("#send")
            wait_js(page, "document.querySelectorAll('#plan-graph .node').length > 0", "the plan while latched")
            time.sleep(2.5)  # past a status poll
            assert page.is_disabled("#execute"), "Run is offered while the robot is latched"
            assert_estop_in_reach(page, "latched")
            accessible(page, "the stop panel")
            shot(page, "11-latched")
            r.delete(names.latch)
            wait_js(page, "document.getElementById('stop-panel').hidden && !document.getElementById('execute').disabled",
                    "the panel gone and Run back after the reset", timeout_s=30)
            r.set(names.latch, latch_record("protective_stop", "force 21.0 N above the 20.0 N ceiling"))
            wait_js(page, "document.getElementById('stop-what').textContent.includes('lifted off the patient')",
                    "a protective stop explained", timeout_s=30)
    finally:
        r.delete(names.latch)


def test_a_spoken_stop_pauses_the_robot_without_a_press(stack: Stack, playwright, redis_url: str,  # type: ignore[no-untyped-def]
                                                        tmp_path: Path) -> None:
    """Issue 24, item 9: with "Spoken stop" on, the page streams the microphone to the server's stop
    spotter; Chromium's fake capture device plays "please stop" (espeak-ng, made now) and the robot's control
    stream gets an interrupt, with no transcript, no Send and no confirmation."""
    import numpy as np

    from server.voice.audio import SAMPLE_RATE, read_wav, write_wav
    from server.voice.tts import synthesize
    from shared.streams import ControlEnvelope, HeartbeatEnvelope, StreamNames, encode_entry

    robot = f"spoken-{uuid4().hex[:6]}"
    names = StreamNames.for_robot(robot, prefix=stack.prefix)
    redis.Redis.from_url(redis_url).xadd(names.heartbeat, encode_entry(HeartbeatEnvelope(robot_id=robot,
                                                                                          source="agent", seq=0)))
    speech = read_wav(synthesize("please stop", tmp_path / "stop.wav", "en-us", 160))
    wav = tmp_path / "capture.wav"  # the fake device loops the file: two seconds of quiet, then "stop"
    write_wav(wav, np.concatenate([np.zeros(2 * SAMPLE_RATE, np.int16), speech, np.zeros(SAMPLE_RATE, np.int16)]))
    with browser_page(playwright, 1280, 800, microphone=wav) as pg:
        log_in(pg, stack, stack.token, robot=robot)
        pg.wait_for_selector("#app:not([hidden])")
        pg.click("#stop-listen")
        wait_js(pg, "document.getElementById('stop-listen').dataset.state === 'listening'", "the spoken stop on",
                timeout_s=30)
        wait_js(pg, "[...document.querySelectorAll('#log li')].some(li => li.textContent.includes('SPOKEN STOP'))",
                "the spoken stop heard", timeout_s=45)
        sent = [e for e in stream_entries(redis_url, names.control) if isinstance(e, ControlEnvelope)]
        assert sent and all(e.action == "interrupt" and "spoken stop" in e.reason for e in sent), sent
        assert pg.locator("#confirm").is_hidden(), "a spoken stop asked for a confirmation"
        shot(pg, "12-spoken-stop")
        pg.click("#stop-listen")
        wait_js(pg, "document.getElementById('stop-listen').dataset.state === 'off'", "the spoken stop off")
