"""The HTTP edge: bearer tokens with roles, request ids and JSON logs, metrics, readiness, CORS,
Redis ACL credentials, and the audit stream of requests, routes and plans."""

from __future__ import annotations

import json
import logging
import time
from collections.abc import Iterator
from uuid import uuid4

import pytest
import redis
from fastapi.testclient import TestClient
from pydantic import SecretStr
from typer.testing import CliRunner

from server.api.app import create_app, redis_url_with_credentials
from server.cli import app as cli_app
from server.observability.audit import audit_stream, decode_audit
from server.observability.logs import configure_logging
from server.security.auth import Authenticator, AuthError, hash_token
from server.settings import AuthSettings, Settings
from tests.server.conftest import OPERATOR_TOKEN, VIEWER_TOKEN, bearer

pytestmark = pytest.mark.model

ROUTE = {"text": "Move the probe to the left carotid artery and start scanning."}


def test_protected_endpoints_refuse_missing_and_wrong_tokens(client: TestClient) -> None:
    for method, path, body in [("POST", "/route", ROUTE), ("POST", "/plan", ROUTE), ("POST", "/answer", ROUTE),
                               ("POST", "/execute", {"plan_id": "x"}), ("GET", "/sessions/x", None),
                               ("POST", "/robots/robot-1/control", {"action": "estop"})]:
        missing = client.request(method, path, json=body, headers={"Authorization": ""})
        assert missing.status_code == 401, (path, missing.text)
        assert "missing bearer token" in missing.json()["detail"]
        assert missing.headers["www-authenticate"] == "Bearer"
        wrong = client.request(method, path, json=body, headers=bearer("usp_not-a-real-token"))
        assert wrong.status_code == 401 and wrong.json()["detail"] == "unknown bearer token", path
        scheme = client.request(method, path, json=body, headers={"Authorization": f"Basic {OPERATOR_TOKEN}"})
        assert scheme.status_code == 401, path
    # Open: liveness, readiness and metrics (a probe or a scraper holds no token).
    for path in ("/health", "/ready", "/metrics"):
        assert client.get(path, headers={"Authorization": ""}).status_code == 200, path


def test_roles_viewer_reads_and_asks_operator_executes(client: TestClient) -> None:
    viewer = bearer(VIEWER_TOKEN)
    assert client.post("/route", json=ROUTE, headers=viewer).status_code == 200
    assert client.get("/sessions/no-such-session", headers=viewer).status_code == 404  # allowed, and absent
    refused = client.post("/execute", json={"plan_id": "x"}, headers=viewer)
    assert refused.status_code == 403 and "operator" in refused.json()["detail"]
    assert client.post("/execute", json={"plan_id": "x"}).status_code == 404  # the operator gets past the guard
    # EventSource cannot send headers: the event stream takes the token as a query parameter too.
    sse = client.get(f"/sessions/no-such-session/events?access_token={VIEWER_TOKEN}", headers={"Authorization": ""})
    assert sse.status_code == 404
    assert client.get("/sessions/no-such-session/events?access_token=bad",
                      headers={"Authorization": ""}).status_code == 401


def test_tokens_are_kept_hashed_and_compared_by_digest() -> None:
    settings = AuthSettings(tokens=[{"name": "a", "role": "viewer", "sha256": hash_token("s3cret")}])
    assert "s3cret" not in settings.model_dump_json()
    auth = Authenticator(settings)
    assert auth.identify("Bearer s3cret").name == "a"
    with pytest.raises(AuthError) as err:
        auth.authorize("Bearer s3cret", "operator")
    assert err.value.status == 403
    with pytest.raises(AuthError):
        auth.identify("Bearer S3CRET")  # tokens are compared exactly
    with pytest.raises(ValueError):
        AuthSettings(tokens=[{"name": "a", "role": "viewer", "sha256": "not-a-digest"}])
    with pytest.raises(AuthError, match="no tokens are configured"):
        Authenticator(AuthSettings()).identify("Bearer anything")
    assert Authenticator(AuthSettings(enabled=False)).identify(None).role == "operator"


def test_auth_token_command_prints_a_token_and_its_hashed_entry() -> None:
    result = CliRunner().invoke(cli_app, ["auth", "token", "--name", "front-desk", "--role", "viewer"])
    assert result.exit_code == 0, result.output
    lines = dict(line.split(": ", 1) for line in result.output.splitlines() if ": " in line and "=" not in line)
    entry = json.loads(lines["entry"])
    assert entry["role"] == "viewer" and entry["sha256"] == hash_token(lines["token"])
    assert lines["token"] not in lines["entry"]
    bad = CliRunner().invoke(cli_app, ["auth", "token", "--name", "has space", "--role", "viewer"])
    assert bad.exit_code == 2 and "error" in bad.output


def test_request_ids_metrics_and_json_logs(client: TestClient) -> None:
    resp = client.post("/route", json=ROUTE, headers={"X-Request-ID": "trace-abc-123"})
    assert resp.headers["x-request-id"] == "trace-abc-123"
    assert client.post("/route", json=ROUTE, headers={"X-Request-ID": "bad id with spaces"}
                       ).headers["x-request-id"] != "bad id with spaces"
    client.post("/plan", json={"text": "Scan the thyroid and save the image."})
    text = client.get("/metrics").text
    assert 'uspilot_request_seconds_count{endpoint="/route"}' in text
    assert 'uspilot_stage_seconds_count{endpoint="route",stage="route"}' in text
    for stage in ("decompose", "select", "validate"):
        assert f'uspilot_stage_seconds_count{{endpoint="plan",stage="{stage}"}}' in text, stage
    assert 'uspilot_batch_size_count{operation="hidden"}' in text
    assert "uspilot_batch_queue_depth" in text
    assert 'uspilot_requests_total{endpoint="/route",status="200"}' in text


def test_json_log_lines_carry_the_request_id(capsys: pytest.CaptureFixture[str]) -> None:
    from server.observability.logs import request_id_var

    configure_logging("json", "INFO")
    try:
        token = request_id_var.set("req-42")
        logging.getLogger("uspilot.test").info("hello", extra={"status": 200})
        request_id_var.reset(token)
        line = capsys.readouterr().err.strip().splitlines()[-1]
        record = json.loads(line)
        assert record["message"] == "hello" and record["request_id"] == "req-42" and record["status"] == 200
        assert record["level"] == "INFO"
    finally:
        configure_logging("text", "INFO")


def test_cors_allows_only_the_configured_origin(settings: Settings, services) -> None:  # type: ignore[no-untyped-def]
    app = create_app(settings.model_copy(update={"cors_origins": ["https://console.clinic.example"]}))
    with TestClient(app) as c:
        pre = {"Access-Control-Request-Method": "POST", "Access-Control-Request-Headers": "authorization"}
        ok = c.options("/route", headers={"Origin": "https://console.clinic.example", **pre})
        assert ok.status_code == 200
        assert ok.headers["access-control-allow-origin"] == "https://console.clinic.example"
        other = c.options("/route", headers={"Origin": "https://evil.example", **pre})
        assert "access-control-allow-origin" not in other.headers


@pytest.fixture
def acl_user(redis_client: redis.Redis, settings: Settings) -> Iterator[tuple[str, str]]:
    """A Redis ACL user that may touch only this test session's keys."""
    name, password = f"uspilot-test-{uuid4().hex[:8]}", uuid4().hex
    redis_client.acl_setuser(name, enabled=True, passwords=[f"+{password}"], keys=[f"{settings.redis_prefix}:*"],
                             commands=["+@all"], reset=True)
    yield name, password
    redis_client.acl_deluser(name)


def test_readiness_follows_redis_and_its_acl_credentials(settings: Settings, services,  # type: ignore[no-untyped-def]
                                                         acl_user: tuple[str, str]) -> None:
    name, password = acl_user
    good = settings.model_copy(update={"redis_username": name, "redis_password": SecretStr(password)})
    assert f"{name}:{password}@" in redis_url_with_credentials(good)
    with TestClient(create_app(good), headers=bearer(OPERATOR_TOKEN)) as c:
        ready = c.get("/ready")
        assert ready.status_code == 200 and ready.json() == {"ready": True, "model": True, "redis": True}
        assert c.post("/route", json=ROUTE).status_code == 200
        entries = redis.Redis.from_url(settings.redis_url).xrevrange(audit_stream(settings.redis_prefix), count=2)
        assert [decode_audit(f)["kind"] for _i, f in entries] == ["route", "request"]
    wrong = settings.model_copy(update={"redis_username": name, "redis_password": SecretStr("wrong")})
    with TestClient(create_app(wrong), headers=bearer(OPERATOR_TOKEN)) as c:
        not_ready = c.get("/ready")
        assert not_ready.status_code == 503 and not_ready.json()["redis"] is False
        assert c.get("/health").status_code == 200  # alive: a Redis outage must not get the pod restarted
        assert c.post("/route", json=ROUTE).status_code == 200  # routing needs no Redis; the audit miss is logged


def test_the_server_beats_for_its_robots(client: TestClient, settings: Settings) -> None:
    from shared.streams import StreamNames, decode_entry

    names = StreamNames.for_robot(settings.execution.default_robot_id, prefix=settings.redis_prefix)
    r = redis.Redis.from_url(settings.redis_url)
    try:
        deadline = time.monotonic() + 5
        while not r.xlen(names.server_heartbeat) and time.monotonic() < deadline:
            time.sleep(0.1)
        newest = r.xrevrange(names.server_heartbeat, count=1)
        assert newest, "no server heartbeat for the default robot"
        env = decode_entry(newest[0][1])
        assert env.kind == "heartbeat" and env.source == "server" and env.robot_id == names.robot_id
        assert r.xlen(names.heartbeat) == 0 or all(  # never on the agent's own stream
            decode_entry(f).source == "agent" for _i, f in r.xrange(names.heartbeat))
    finally:
        r.close()
