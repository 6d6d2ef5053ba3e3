"""POST /voice/transcribe: the console's microphone button, transcribed offline on the server.

The browser records a WAV and posts it; the same recogniser and wake-word matcher as ``uspilot voice``
(server/voice/) turn it into the request text, which the console then sends to /plan like typed text.
Nothing here plans or moves anything: the text comes back to the person who spoke it, to read first.
The recogniser is built on first use (the domain model takes seconds to build the first time) and one
pocketsphinx decoder serves every request in turn, behind a lock (a decoder is not thread-safe).
"""

from __future__ import annotations

import threading
from typing import Annotated, Any

from fastapi import APIRouter, Depends, HTTPException, Request, status
from pydantic import BaseModel
from starlette.concurrency import run_in_threadpool

from server.api.deps import ViewerDep
from server.settings import Settings
from server.voice.audio import AudioInputError, decode_wav
from server.voice.text import written_form
from server.voice.wake import WakeWord

router = APIRouter(tags=["voice"])

TRANSCRIBE_PATH = "/voice/transcribe"


class Transcription(BaseModel):
    #: The request to send on: the words after the wake word when one opened the recording, else all of
    #: them, in written form ("" when nothing was understood).
    text: str
    #: What the recogniser heard, normalised (digits spelled out, no punctuation).
    heard: str
    woke: bool
    audio_s: float
    decode_s: float
    recogniser: str


class VoiceTranscriber:
    """The app's one recogniser and wake-word matcher, built lazily and used one request at a time."""

    def __init__(self, settings: Settings) -> None:
        self.settings = settings
        self._lock = threading.Lock()
        self._transcriber: Any = None
        self._wake = WakeWord(settings.voice.wake_phrases, settings.voice.wake_window_words,
                              settings.voice.wake_min_relative, settings.voice.wake_min_alone)

    def transcribe(self, wav: bytes) -> Transcription:
        samples = decode_wav(wav, "the recording")
        with self._lock:
            if self._transcriber is None:
                from server.voice.stt import build_transcriber

                self._transcriber = build_transcriber(self.settings)
            heard = self._transcriber.transcribe(samples)
        match = self._wake.match(heard.text, heard.words)
        return Transcription(text=written_form(match.command), heard=heard.text, woke=match.woke,
                             audio_s=round(heard.audio_s, 3), decode_s=round(heard.decode_s, 3),
                             recogniser=self._transcriber.name)


def get_transcriber(request: Request) -> VoiceTranscriber:
    return request.app.state.voice


TranscriberDep = Annotated[VoiceTranscriber, Depends(get_transcriber)]


async def read_capped(request: Request, limit: int) -> bytes:
    """The body, refused with 413 past ``limit`` even when it comes chunked (no Content-Length)."""
    chunks, size = [], 0
    async for chunk in request.stream():
        size += len(chunk)
        if size > limit:
            raise HTTPException(status.HTTP_413_REQUEST_ENTITY_TOO_LARGE, f"recording over {limit} bytes")
        chunks.append(chunk)
    return b"".join(chunks)


@router.post(TRANSCRIBE_PATH, response_model=Transcription,
             summary="Transcribe a recorded request (16-bit PCM WAV, any rate 8-192 kHz) offline",
             openapi_extra={"requestBody": {"required": True, "content": {"audio/wav": {"schema": {
                 "type": "string", "format": "binary"}}}}})
async def transcribe(request: Request, voice: TranscriberDep, _who: ViewerDep) -> Transcription:
    body = await read_capped(request, voice.settings.voice.max_upload_bytes)
    if not body:
        raise HTTPException(status.HTTP_422_UNPROCESSABLE_CONTENT, "the request body must be a WAV recording")
    try:
        return await run_in_threadpool(voice.transcribe, body)
    except AudioInputError as exc:
        raise HTTPException(status.HTTP_422_UNPROCESSABLE_CONTENT, str(exc)) from None
