"""``/voice/stop-listen``: the console's always-on stop path, a WebSocket of raw audio.

The page streams its microphone as int16 mono 16 kHz PCM in small binary messages; the server's
:class:`~server.voice.stop_spotter.StopSpotter` listens, and a stop word ("stop", "wait", "hold on",
"ouch", "that hurts", "too hard", "emergency") sends an ``interrupt`` to the robot at once (audited as a
control, like a pressed Interrupt) and tells the page. Nothing is transcribed, routed or confirmed on this
path: a stop must never wait for a reading of the words, and an interrupt only holds the probe (a
person resumes it). Any role may stop (H12), so a viewer's token is enough. The token comes as
``?access_token=`` (a browser's WebSocket cannot send headers); a refused token closes with 1008. A
text message ``ping`` is answered ``{"pong": true, "audio_s": …}`` after everything sent before it was
heard, so a client knows where the listener is.
"""

from __future__ import annotations

import numpy as np
from fastapi import APIRouter, HTTPException, WebSocket, WebSocketDisconnect
from starlette.concurrency import run_in_threadpool

from server.api.execution import audited_control
from server.security.auth import AuthError
from server.voice.audio import SAMPLE_RATE
from server.voice.stop_spotter import SHIPPED, SpotterCheckpoint, StopSpotter

router = APIRouter(tags=["voice"])

STOP_LISTEN_PATH = "/voice/stop-listen"
#: WebSocket close codes: a policy refusal (token), a message too big, the spotter unavailable.
POLICY, TOO_BIG, UNAVAILABLE = 1008, 1009, 1011


def spotter_for(websocket: WebSocket) -> StopSpotter:
    """A fresh streaming state over the app's one loaded checkpoint."""
    state = websocket.app.state
    voice = state.settings.voice
    if getattr(state, "stop_checkpoint", None) is None:
        state.stop_checkpoint = SpotterCheckpoint.load(voice.stop_checkpoint or SHIPPED)
    return StopSpotter(state.stop_checkpoint, threshold=voice.stop_threshold)


@router.websocket(STOP_LISTEN_PATH)
async def stop_listen(websocket: WebSocket, robot_id: str, access_token: str = "") -> None:
    await websocket.accept()
    state = websocket.app.state
    try:
        who = state.auth.authorize(f"Bearer {access_token}" if access_token else None, "viewer")
    except AuthError as exc:
        await state.audit.record("refused", None, path=STOP_LISTEN_PATH, status=exc.status, reason=exc.reason)
        await websocket.send_json({"error": exc.reason})
        await websocket.close(POLICY, exc.reason[:120])
        return
    if not state.settings.voice.stop_listen:
        await websocket.send_json({"error": "the spoken stop path is switched off on this server (voice.stop_listen)"})
        await websocket.close(UNAVAILABLE)
        return
    try:
        spotter = await run_in_threadpool(spotter_for, websocket)
    except (OSError, KeyError, RuntimeError) as exc:
        await websocket.send_json({"error": f"the stop spotter could not be loaded: {exc}"})
        await websocket.close(UNAVAILABLE)
        return
    await websocket.send_json({"listening": True, "threshold": spotter.threshold})
    limit = state.settings.voice.stop_max_message_bytes
    samples_heard = 0
    try:
        while True:
            message = await websocket.receive()
            if message["type"] == "websocket.disconnect":
                return
            if message.get("text") is not None:
                if message["text"].strip() == "ping":
                    await websocket.send_json({"pong": True, "audio_s": round(samples_heard / SAMPLE_RATE, 3)})
                continue
            data = message.get("bytes") or b""
            if len(data) > limit or len(data) % 2:
                await websocket.send_json({"error": f"send int16 PCM in messages of at most {limit} bytes"})
                await websocket.close(TOO_BIG)
                return
            samples_heard += len(data) // 2
            heard = await run_in_threadpool(spotter.feed, np.frombuffer(data, dtype="<i2"))
            if heard is None:
                continue
            reason = f"spoken stop (stop spotter, p={heard.probability:.2f}), no transcript"
            try:
                out = await audited_control(websocket, state.link, state.audit, who, robot_id, "interrupt", None,
                                            reason)
            except HTTPException as exc:
                await websocket.send_json({"error": f"the stop was NOT sent: {exc.detail}", "heard": True})
                continue
            await websocket.send_json({"stopped": True, "t_s": round(heard.t_s, 3),
                                       "probability": round(heard.probability, 3), "command_id": out["command_id"]})
    except WebSocketDisconnect:
        return
