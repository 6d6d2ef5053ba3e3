"""wake → transcribe → ask the service → speak: one turn per utterance, from a microphone or WAV files.

The loop reaches the pipeline through one narrow interface, :class:`Understanding`, with the same
JSON as the HTTP API: :class:`OverHttp` calls a running server (``POST /plan``, then ``POST /answer`` for
questions, with a bearer token), :class:`InProcess` calls the :class:`~server.services.Services` the
server itself would use (offline WAV mode). ``/plan`` routes the request itself, so no separate
``/route`` call is made. The loop never executes a plan: it speaks the validated API chain back as a
confirmation, and starting it stays an operator's act (the console's or ``POST /execute``).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np

from server.voice.stt import Transcriber
from server.voice.text import written_form
from server.voice.tts import Speaker
from server.voice.wake import WakeWord

if TYPE_CHECKING:
    import httpx

    from server.services import Services

#: What the loop says back in each situation that is not an answer or a plan.
PROMPT_AWAKE = "Yes?"
REPLY_UNSURE = "Sorry, I did not catch that. Could you say it again?"
REPLY_INVALID = "I could not make a safe plan for that request, so nothing will be sent to the robot."
REPLY_NO_STEPS = "I understood a command but found no robot steps for it."


class ServiceError(RuntimeError):
    """The service refused the request or could not be reached; the message says which and why."""


class Understanding(Protocol):
    def plan(self, text: str) -> dict[str, Any]: ...

    def answer(self, text: str) -> dict[str, Any]: ...


class InProcess:
    """The pipeline in this process: the very code behind ``POST /plan`` and ``POST /answer``."""

    def __init__(self, services: Services) -> None:
        self.services = services

    def plan(self, text: str) -> dict[str, Any]:
        return self.services.plan(text).to_json()

    def answer(self, text: str) -> dict[str, Any]:
        return self.services.answer(text).model_dump(mode="json")


class OverHttp:
    """A running USPilot server, with a bearer token (a viewer's is enough: the loop only plans)."""

    def __init__(self, base_url: str, token: str | None, timeout_s: float = 120.0,
                 client: httpx.Client | None = None) -> None:
        """``client`` replaces the connection (an ASGI test client, say); the token still goes with it."""
        import httpx

        headers = {"Authorization": f"Bearer {token}"} if token else {}
        self._client = client or httpx.Client(base_url=base_url.rstrip("/"), timeout=timeout_s)
        self._headers = headers
        self._httpx = httpx

    def _post(self, path: str, text: str) -> dict[str, Any]:
        try:
            response = self._client.post(path, json={"text": text}, headers=self._headers)
        except self._httpx.HTTPError as exc:
            raise ServiceError(f"cannot reach the server at {self._client.base_url}: {exc}") from None
        if response.status_code in (401, 403):
            raise ServiceError(f"the server refused the token ({response.status_code}): give --token or set "
                               "USPILOT_TOKEN")
        if response.status_code >= 400:
            try:
                detail = response.json().get("detail")
            except ValueError:
                detail = response.text[:200]
            raise ServiceError(f"{path} answered {response.status_code}: {detail}")
        return response.json()

    def plan(self, text: str) -> dict[str, Any]:
        return self._post("/plan", text)

    def answer(self, text: str) -> dict[str, Any]:
        return self._post("/answer", text)

    def close(self) -> None:
        self._client.close()


@dataclass
class VoiceTurn:
    """What happened to one utterance (one JSON line of ``uspilot voice``)."""

    source: str
    transcript: str
    audio_s: float
    stt_s: float
    woke: bool
    #: The request as sent to the service: the words after the wake word, in written form.
    command: str = ""
    intent: str | None = None
    reply: str | None = None
    plan_id: str | None = None
    apis: list[str] = field(default_factory=list)
    valid: bool | None = None
    organ: str | None = None
    service_s: float = 0.0
    reply_wav: str | None = None

    def to_json(self) -> dict[str, Any]:
        out = asdict(self)
        for key in ("audio_s", "stt_s", "service_s"):
            out[key] = round(out[key], 3)
        return out


def _say_step(step: dict[str, Any]) -> str:
    args = ", ".join(str(v).replace("_", " ") for v in step.get("args", {}).values())
    name = step["api"].replace("_", " ")
    return f"{name} {args}".strip()


def plan_confirmation(plan: dict[str, Any]) -> str:
    """The spoken confirmation of a validated plan: its API calls in order, then who starts it."""
    steps = "; ".join(_say_step(s) for s in plan["steps"])
    return f"Plan ready, {len(plan['steps'])} steps: {steps}. Waiting for the operator to start it."


class VoiceLoop:
    def __init__(self, transcriber: Transcriber, understanding: Understanding, wake: WakeWord,
                 speaker: Speaker | None = None, followup_s: float = 8.0,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.transcriber, self.understanding, self.wake, self.speaker = transcriber, understanding, wake, speaker
        self.followup_s = followup_s
        self._clock = clock
        self._awake_until = -1.0

    def hear(self, samples: np.ndarray, source: str = "") -> VoiceTurn:
        """One utterance: ignored unless it starts with the wake word (or follows a bare one)."""
        heard = self.transcriber.transcribe(samples)
        match = self.wake.match(heard.text, heard.words)
        turn = VoiceTurn(source=source, transcript=heard.text, audio_s=heard.audio_s, stt_s=heard.decode_s,
                         woke=match.woke)
        awake = self._clock() <= self._awake_until
        self._awake_until = -1.0
        if match.woke and not match.command:
            self._awake_until = self._clock() + self.followup_s
            return self._speak(turn, PROMPT_AWAKE)
        if not match.woke and not awake:
            return turn
        turn.command = written_form(match.command)
        if not turn.command:
            return turn
        t0 = time.perf_counter()
        turn.reply = self._respond(turn)
        turn.service_s = time.perf_counter() - t0
        return self._speak(turn, turn.reply)

    def _respond(self, turn: VoiceTurn) -> str:
        out = self.understanding.plan(turn.command)
        turn.intent = out["intent"]
        if out.get("emergency"):
            # Emergency words: the plan is an interrupt (sent by POST /plan itself); say what to do.
            turn.apis = [s["api"] for s in out["steps"]]
            return str(out["advice"])
        if turn.intent == "robot":
            turn.plan_id, turn.valid = out["plan_id"], out["valid"]
            turn.apis = [s["api"] for s in out["steps"]]
            turn.organ = next((s["args"]["organ"] for s in out["steps"] if "organ" in s.get("args", {})), None)
            if not out["valid"]:
                return REPLY_INVALID
            return plan_confirmation(out) if out["steps"] else REPLY_NO_STEPS
        if turn.intent == "qa":
            return self.understanding.answer(turn.command)["text"]
        return REPLY_UNSURE

    def _speak(self, turn: VoiceTurn, text: str) -> VoiceTurn:
        turn.reply = text
        if self.speaker is not None:
            written = self.speaker.say(text)
            turn.reply_wav = str(written) if written else None
        return turn
