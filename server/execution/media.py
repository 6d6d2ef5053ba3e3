"""What the console shows besides step events: a session's latest ultrasound frame, a report's key
frames (the report itself: server/execution/reports.py), and a robot's liveness. Read-only views of what
the agent wrote to Redis.

Frames are the big entries of the link (tens of KiB each, the stream trimmed to ~30 s), so the latest
frame is found by paging backwards a few entries at a time, never by reading the whole stream.
"""

from __future__ import annotations

import base64
from dataclasses import dataclass
from typing import Any

from server.execution.link import RobotLink, Session
from shared.errors import EnvelopeError
from shared.latch import describe_latch
from shared.streams import FrameEnvelope, decode_entry

#: Entries read per XREVRANGE page, and the most looked at, when searching for a session's latest frame.
FRAME_PAGE = 4
FRAME_SCAN_MAX = 24
#: Key frames returned with a report (the report lists up to 20; the console shows a few).
MAX_KEY_FRAMES = 6
#: The suffix ``save_images`` gives the frames it re-publishes (PNG copies of the key frames).
SAVED_SUFFIX = "-saved"


@dataclass(frozen=True)
class Frame:
    frame_id: str
    source: str
    t: float
    step_index: int | None
    width: int
    height: int
    media_type: str
    data: bytes


def _frame(fields: dict) -> FrameEnvelope | None:
    try:
        env = decode_entry(fields)
    except EnvelopeError:
        return None
    return env if isinstance(env, FrameEnvelope) else None


def _as_frame(env: FrameEnvelope) -> Frame:
    return Frame(frame_id=env.frame_id, source=env.source, t=env.t, step_index=env.step_index, width=env.width,
                 height=env.height, media_type=f"image/{env.encoding}", data=base64.b64decode(env.data_b64))


async def latest_frame(link: RobotLink, session: Session, source: str = "ultrasound") -> Frame | None:
    """The newest frame of ``source`` the agent streamed for this session's plan, None if none is recent."""
    stream = link.names(session.robot_id).frames
    upper, seen = "+", 0
    while seen < FRAME_SCAN_MAX:
        page = await link.redis.xrevrange(stream, max=upper, count=FRAME_PAGE)
        if not page:
            return None
        for entry_id, fields in page:
            seen += 1
            env = _frame(fields)
            if env is not None and env.plan_id == session.plan_id and env.source == source:
                return _as_frame(env)
        last = page[-1][0].decode() if isinstance(page[-1][0], bytes) else page[-1][0]
        upper = f"({last}"
    return None


async def key_frames(link: RobotLink, session: Session, frame_ids: list[str]) -> list[dict[str, Any]]:
    """The report's key frames still on the frames stream (a saved PNG copy preferred), in report order."""
    wanted = list(dict.fromkeys(frame_ids))
    found: dict[str, FrameEnvelope] = {}
    for _id, fields in await link.redis.xrange(link.names(session.robot_id).frames):
        env = _frame(fields)
        if env is None or env.plan_id != session.plan_id:
            continue
        base = env.frame_id.removesuffix(SAVED_SUFFIX)
        if base in wanted and (base not in found or env.frame_id.endswith(SAVED_SUFFIX)):
            found[base] = env
    out = []
    for frame_id in wanted:
        if frame_id in found and len(out) < MAX_KEY_FRAMES:
            env = found[frame_id]
            out.append({"frame_id": frame_id, "t": env.t, "step_index": env.step_index, "width": env.width,
                        "height": env.height, "url": f"data:image/{env.encoding};base64,{env.data_b64}"})
    return out


async def robot_status(link: RobotLink, robot_id: str | None) -> dict[str, Any]:
    """Online (a heartbeat within the limit), the heartbeat's age, the e-stop latch, what the agent says it is
    doing, and the robot's latest session (a console that reloads reconnects to it), for the banner."""
    names = link.names(robot_id)
    beat = await link.last_heartbeat(names)
    age = link.heartbeat_age(beat)
    latch = await link.redis.get(names.latch)
    return {"robot_id": names.robot_id, "online": age is not None and age <= link.settings.heartbeat_max_age_s,
            "heartbeat_age_s": None if age is None else round(age, 2),
            "estop_latched": latch is not None,
            "estop_reason": describe_latch(latch) if latch is not None else None,
            "agent_state": beat.state if beat is not None else None,
            "exam_setpoint_n": beat.exam_setpoint_n if beat is not None else None,
            "latest_session_id": await link.latest_session_id(names)}
