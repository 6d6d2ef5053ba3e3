"""The always-on spoken stop (issue 24, item 9): audio in over a WebSocket, an interrupt out, no transcript.

Real app, real Redis, the shipped spotter checkpoint, speech from espeak-ng.
"""

from __future__ import annotations

from pathlib import Path
from uuid import uuid4

import numpy as np
import pytest
import redis
from fastapi.testclient import TestClient
from starlette.websockets import WebSocketDisconnect

from server.settings import Settings
from server.voice.audio import SAMPLE_RATE, read_wav
from server.voice.stop_spotter import SHIPPED, StopSpotter
from server.voice.tts import synthesize
from shared.streams import ControlEnvelope, HeartbeatEnvelope, StreamNames, decode_entry, encode_entry
from tests.server.conftest import VIEWER_TOKEN

BLOCK = 640  # 40 ms of int16 samples


def speech(text: str, tmp_path: Path, voice: str = "en-us", speed: int = 160) -> np.ndarray:
    said = read_wav(synthesize(text, tmp_path / "said.wav", voice, speed))
    quiet = np.zeros(int(0.5 * SAMPLE_RATE), np.int16)
    return np.concatenate([quiet, said, quiet, quiet])


def _fires(spotter: StopSpotter, audio: np.ndarray) -> bool:
    spotter.reset()
    return any(spotter.feed(b) is not None for b in np.array_split(audio, len(audio) // BLOCK))


#: Clean stops and requests in two voices: a floor for the shipped checkpoint, not its figures (those are
#: `uspilot bench stop` on held-out voices, docs/voice.md: about half of all stops there).
STOPS = ["stop stop", "please stop", "emergency", "hold on", "that hurts", "stop"]
REQUESTS = ["Please scan the liver and send the report to hepatology.", "Put gel on the skin first.",
            "How long does the scan take?"]


def test_the_shipped_spotter_hears_stops_and_not_requests(tmp_path: Path) -> None:
    spotter = StopSpotter.load(SHIPPED)
    heard = {(t, v): _fires(spotter, speech(t, tmp_path, v)) for t in STOPS for v in ("en-us", "en-gb")}
    assert sum(heard.values()) >= len(heard) // 2, heard
    fired = {(t, v) for t in REQUESTS for v in ("en-us", "en-gb") if _fires(spotter, speech(t, tmp_path, v))}
    assert not fired, f"ordinary requests heard as a stop: {fired}"


def test_a_spoken_stop_interrupts_the_robot_without_a_transcript(
    client: TestClient, settings: Settings, redis_url: str, tmp_path: Path
) -> None:
    robot = f"listen-{uuid4().hex[:6]}"
    names = StreamNames.for_robot(robot, prefix=settings.redis_prefix)
    r = redis.Redis.from_url(redis_url)
    r.xadd(names.heartbeat, encode_entry(HeartbeatEnvelope(robot_id=robot, source="agent", seq=0)))
    audio = speech("please stop", tmp_path)
    with client.websocket_connect(f"/voice/stop-listen?robot_id={robot}&access_token={VIEWER_TOKEN}") as ws:
        assert ws.receive_json()["listening"] is True
        for block in np.array_split(audio, len(audio) // BLOCK):
            ws.send_bytes(block.astype("<i2").tobytes())
        ws.send_text("ping")  # answered after all the audio above was heard: the test never waits forever
        replies = []
        while not (replies and replies[-1].get("pong")):
            replies.append(ws.receive_json())
    assert replies[-1]["audio_s"] == round(len(audio) / 16000, 3), replies
    stops = [m for m in replies if m.get("stopped")]
    assert len(stops) == 1 and 0 < stops[0]["probability"] <= 1, replies
    sent = [decode_entry(f) for _i, f in r.xrange(names.control)]
    assert [e.action for e in sent if isinstance(e, ControlEnvelope)] == ["interrupt"], sent
    assert "spoken stop" in sent[0].reason and "no transcript" in sent[0].reason
    r.close()


@pytest.mark.parametrize(("query", "says"), [("", "token"), ("&access_token=not-a-token", "token")])
def test_a_listener_without_a_valid_token_is_refused(client: TestClient, query: str, says: str) -> None:
    with client.websocket_connect(f"/voice/stop-listen?robot_id=robot-1{query}") as ws:
        assert says in ws.receive_json()["error"].lower()
        with pytest.raises(WebSocketDisconnect) as closed:
            ws.receive_bytes()
    assert closed.value.code == 1008


def test_an_oversized_or_odd_message_closes_the_listener(client: TestClient, settings: Settings) -> None:
    for data in (b"\0" * (settings.voice.stop_max_message_bytes + 2), b"\0\0\0"):
        with client.websocket_connect(f"/voice/stop-listen?robot_id=robot-1&access_token={VIEWER_TOKEN}") as ws:
            ws.receive_json()
            ws.send_bytes(data)
            assert "int16" in ws.receive_json()["error"]
            with pytest.raises(WebSocketDisconnect) as closed:
                ws.receive_bytes()
        assert closed.value.code == 1009
