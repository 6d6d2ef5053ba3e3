"""The console is served by the server at / (plain files, nothing from a CDN), beside the API, /docs and
/metrics; its media endpoints (latest frame, report with key frames, robot status) read what an agent
writes to Redis and refuse callers without a token."""

from __future__ import annotations

import base64
import re
import tomllib
from fnmatch import fnmatch
from pathlib import Path
from uuid import uuid4

import cv2
import numpy as np
import pytest
import redis
from fastapi.testclient import TestClient

from robot_agent.skills.analysis import OUTLINE_MAX_POINTS, outline
from server.console.routes import STATIC_DIR
from server.settings import Settings
from shared.streams import (
    ControlEnvelope,
    FrameEnvelope,
    HeartbeatEnvelope,
    ReportEnvelope,
    StreamNames,
    decode_entry,
    encode_entry,
)
from tests.server.conftest import VIEWER_TOKEN, bearer

pytestmark = pytest.mark.model

ROOT = Path(__file__).resolve().parents[2]
#: The only absolute URL allowed in an asset: the SVG namespace, a name that is never fetched.
ALLOWED_URLS = {"http://www.w3.org/2000/svg"}


def _assets() -> list[Path]:
    return sorted(p for p in STATIC_DIR.iterdir() if p.is_file())


def test_the_page_and_every_asset_it_names_are_served(client: TestClient) -> None:
    page = client.get("/", headers={"Authorization": ""})
    assert page.status_code == 200 and page.headers["content-type"].startswith("text/html")
    assert '<script type="module" src="/console/main.js">' in page.text
    named = set(re.findall(r'(?:src|href)="(/console/[^"]+)"', page.text))
    for js in STATIC_DIR.glob("*.js"):  # the modules' own imports, resolved relative to /console/
        named |= {f"/console/{m}" for m in re.findall(r'from "\./([^"]+)"', js.read_text())}
    assert {"/console/main.js", "/console/console.css", "/console/graph.js", "/console/forceplot.js"} <= named
    for path in sorted(named):
        resp = client.get(path)
        assert resp.status_code == 200, path
        assert (STATIC_DIR / path.removeprefix("/console/")).read_bytes() == resp.content
    assert client.get("/console/main.js").headers["content-type"].startswith(("text/javascript",
                                                                               "application/javascript"))
    assert client.get("/console/nope.js").status_code == 404


def test_no_asset_fetches_anything_from_another_host() -> None:
    for path in _assets():
        text = path.read_text()
        urls = set(re.findall(r"(?:https?:)?//[\w.-]+\.[a-z]{2,}[^\s\"')]*", text)) - ALLOWED_URLS
        assert not urls, f"{path.name} names outside URLs: {urls}"
        assert not re.search(r"cdn|unpkg|jsdelivr|googleapis|cloudflare", text, re.IGNORECASE), path.name


def test_every_asset_ships_as_package_data() -> None:
    patterns = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["package-data"][
        "server.console"]
    for path in _assets():
        assert any(fnmatch(f"static/{path.name}", p) for p in patterns), f"{path.name} is not package data"


def test_the_api_docs_and_metrics_still_answer_beside_the_console(client: TestClient) -> None:
    assert client.get("/docs").status_code == 200
    assert client.get("/metrics").status_code == 200
    schema = client.get("/openapi.json").json()
    assert "/" not in schema["paths"] and "/sessions/{session_id}/frame" in schema["paths"]
    config = client.get("/console/config.json", headers={"Authorization": ""}).json()
    assert config["default_robot_id"] and config["auth_enabled"] is True


def test_media_endpoints_need_a_token(client: TestClient) -> None:
    for path in ("/sessions/abc/frame", "/sessions/abc/report", "/robots/robot-1/status"):
        assert client.get(path, headers={"Authorization": ""}).status_code == 401, path
    assert client.get("/sessions/abc/frame", headers=bearer(VIEWER_TOKEN)).status_code == 404
    assert client.get("/sessions/abc/report", headers=bearer(VIEWER_TOKEN)).status_code == 404


def _jpeg(value: int) -> bytes:
    ok, buf = cv2.imencode(".jpg", np.full((24, 32), value, np.uint8))
    assert ok
    return buf.tobytes()


def test_latest_frame_report_and_robot_status_come_from_the_agents_streams(
    client: TestClient, settings: Settings, redis_url: str
) -> None:
    robot = "console-media-robot"
    names = StreamNames.for_robot(robot, prefix=settings.redis_prefix)
    r = redis.Redis.from_url(redis_url)
    assert client.get(f"/robots/{robot}/status").json()["online"] is False
    r.xadd(names.heartbeat, encode_entry(HeartbeatEnvelope(robot_id=robot, source="agent", seq=0)))
    status = client.get(f"/robots/{robot}/status", headers=bearer(VIEWER_TOKEN)).json()
    assert status["online"] is True and status["estop_latched"] is False
    plan = {"request": "scan the thyroid", "graph_id": "ultrasound", "planner": "test", "edges": [[0, 1]],
            "steps": [{"api": "segment_organ", "args": {"organ": "thyroid"}},
                      {"api": "publish_report", "args": {"department": "endocrinology"}}]}
    assert status["latest_session_id"] is None and status["agent_state"] == "ok"
    session = client.post("/execute", json={"plan": plan, "robot_id": robot}).json()
    sid, plan_id = session["session_id"], session["plan_id"]
    # A console that reloads finds the session again, with the plan to redraw.
    assert client.get(f"/robots/{robot}/status").json()["latest_session_id"] == sid
    again = client.get(f"/sessions/{sid}").json()
    assert [s["api"] for s in again["plan"]["steps"]] == ["segment_organ", "publish_report"], again
    assert client.get(f"/sessions/{sid}/frame").status_code == 204  # nothing streamed yet

    def frame(frame_id: str, value: int, source: str = "ultrasound", plan: str = plan_id) -> None:
        r.xadd(names.frames, encode_entry(FrameEnvelope(
            robot_id=robot, frame_id=frame_id, source=source, t=1.0, encoding="jpeg", width=32, height=24,
            data_b64=base64.b64encode(_jpeg(value)).decode(), plan_id=plan, step_index=0)))

    frame("us-1", 40)
    frame("us-2", 200)
    frame("cam-1", 90, source="camera_rgb")  # newer, but not an ultrasound frame
    frame("other-1", 10, plan="another-plan")  # newer, but another plan's
    resp = client.get(f"/sessions/{sid}/frame?access_token={VIEWER_TOKEN}", headers={"Authorization": ""})
    assert resp.status_code == 200 and resp.headers["content-type"] == "image/jpeg"
    assert resp.headers["etag"] == '"us-2"' and resp.headers["x-step-index"] == "0"
    pixels = cv2.imdecode(np.frombuffer(resp.content, np.uint8), cv2.IMREAD_GRAYSCALE)
    assert abs(float(pixels.mean()) - 200) < 5
    assert client.get(f"/sessions/{sid}/frame", headers={"If-None-Match": '"us-2"'}).status_code == 304

    assert client.get(f"/sessions/{sid}/report").status_code == 404  # not drafted yet
    frame("us-1-saved", 120)
    r.xadd(names.report_drafts, encode_entry(ReportEnvelope(
        robot_id=robot, plan_id=plan_id, department="endocrinology", organ="thyroid",
        findings=["thyroid visualised"], key_frame_ids=["us-1", "us-gone"])))
    report = client.get(f"/sessions/{sid}/report", headers=bearer(VIEWER_TOKEN)).json()
    assert report["findings"] == ["thyroid visualised"] and report["department"] == "endocrinology"
    assert report["status"] == "draft" and report["signed_by"] is None
    # The saved copy stands in for us-1; a key frame trimmed off the stream is left out, not an error.
    assert [k["frame_id"] for k in report["key_frames"]] == ["us-1"]
    data = base64.b64decode(report["key_frames"][0]["url"].split(",", 1)[1])
    assert abs(float(cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_GRAYSCALE).mean()) - 120) < 5
    r.close()


def test_the_segmentation_outline_is_a_small_polygon_in_image_fractions() -> None:
    mask = np.zeros((200, 300), bool)
    yy, xx = np.mgrid[:200, :300]
    mask[((xx - 150) / 80) ** 2 + ((yy - 100) / 50) ** 2 < 1] = True
    pts = np.array(outline(mask))
    assert 8 <= len(pts) <= OUTLINE_MAX_POINTS
    assert pts[:, 0].min() == pytest.approx(70 / 300, abs=0.02) and pts[:, 0].max() == pytest.approx(229 / 300, abs=0.02)
    assert pts[:, 1].min() == pytest.approx(50 / 200, abs=0.02) and pts[:, 1].max() == pytest.approx(149 / 200, abs=0.02)
    assert outline(np.zeros((10, 10), bool)) == []


def test_a_key_frame_is_never_dropped_for_coming_too_soon(redis_client, stream_names) -> None:  # type: ignore[no-untyped-def]
    from robot_agent.daemon.publisher import FramePublisher, LinkState

    now = [100.0]
    pub = FramePublisher(redis_client, robot_id=stream_names.robot_id, stream=stream_names.frames, maxlen=50,
                         min_interval_s=0.1, link=LinkState(), clock=lambda: now[0])
    kw = {"source": "ultrasound", "t": 1.0, "encoding": "jpeg", "width": 32, "height": 24, "data": _jpeg(9)}
    assert pub.publish_frame(frame_id="live-1", **kw)
    assert not pub.publish_frame(frame_id="live-2", **kw)  # a live frame 0 s later: over the rate, dropped
    assert pub.publish_frame(frame_id="key-1", key=True, **kw)  # the report's key frame gets through
    ids = [decode_entry(f).frame_id for _i, f in redis_client.xrange(stream_names.frames)]
    assert ids == ["live-1", "key-1"]


def test_the_estop_needs_no_token_for_a_known_robot_and_says_why_for_an_unknown_one(
    client: TestClient, settings: Settings, redis_url: str
) -> None:
    """A stop is never harder than a start (docs/console.md): with ``auth.anonymous_estop`` an e-stop
    without a token (or with a wrong one) reaches a robot that has a heartbeat, on its emergency stream,
    audited as anonymous; a made-up robot id gets a 404 in words and no stream; any token works as usual."""
    robot = f"estop-{uuid4().hex[:6]}"
    names = StreamNames.for_robot(robot, prefix=settings.redis_prefix)
    r = redis.Redis.from_url(redis_url)
    r.xadd(names.heartbeat, encode_entry(HeartbeatEnvelope(robot_id=robot, source="agent", seq=0)))
    for headers in ({"Authorization": ""}, {"Authorization": "Bearer not-a-token"}, bearer(VIEWER_TOKEN)):
        resp = client.post(f"/robots/{robot}/estop", headers=headers, json={"reason": "test"})
        assert resp.status_code == 202, resp.text
    stops = [decode_entry(f) for _i, f in r.xrange(names.emergency)]
    assert all(isinstance(e, ControlEnvelope) and e.action == "estop" for e in stops) and len(stops) == 3
    assert ["no token" in e.reason for e in stops] == [True, True, False], [e.reason for e in stops]
    unknown = f"nobody-{uuid4().hex[:6]}"
    resp = client.post(f"/robots/{unknown}/estop", headers={"Authorization": ""})
    assert resp.status_code == 404 and "not known" in resp.json()["detail"], resp.text
    assert not r.exists(StreamNames.for_robot(unknown, prefix=settings.redis_prefix).emergency)
    # Any token stops any robot, known or not, as /control does.
    assert client.post(f"/robots/{unknown}/estop").status_code == 202


def test_without_anonymous_estop_a_stop_needs_a_token(settings: Settings) -> None:
    from server.api.app import create_app

    strict = settings.model_copy(update={"auth": settings.auth.model_copy(update={"anonymous_estop": False})})
    with TestClient(create_app(strict)) as app_client:
        resp = app_client.post(f"/robots/{settings.execution.default_robot_id}/estop")
        assert resp.status_code == 401 and "token" in resp.json()["detail"].lower(), resp.text
