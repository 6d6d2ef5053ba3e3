"""``uspilot voice`` and ``uspilot bench voice`` (mounted by server/cli.py)."""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path
from typing import Annotated, Any

import typer

EXIT_BAD_INPUT = 2
EXIT_UNAVAILABLE = 3


def _fail(message: str, code: int = EXIT_BAD_INPUT) -> None:
    typer.echo(f"uspilot: {message}", err=True)
    raise typer.Exit(code)


def _emit(obj: dict[str, Any]) -> None:
    sys.stdout.write(json.dumps(obj, ensure_ascii=False) + "\n")
    sys.stdout.flush()


def voice(
    wav: Annotated[list[Path] | None, typer.Option("--wav", help="A WAV file, one utterance; repeat for a "
                                                   "conversation (a bare 'Hey Doctor' then the request).")] = None,
    mic: Annotated[bool, typer.Option("--mic", help="Listen on the default microphone (needs sounddevice and "
                                      "PortAudio) until Ctrl-C.")] = False,
    server: Annotated[str | None, typer.Option(help="A running server's URL (settings: USPILOT_VOICE__SERVER_URL); "
                                               "without it the pipeline runs in this process.")] = None,
    token: Annotated[str | None, typer.Option(envvar="USPILOT_TOKEN", help="Bearer token for --server.")] = None,
    reply_dir: Annotated[Path | None, typer.Option(help="Also write each spoken reply here as reply-NNN.wav.")
                         ] = None,
    speak: Annotated[bool | None, typer.Option("--speak/--no-speak", help="Play replies on the sound card "
                                               "(default: on with --mic, off with --wav).")] = None,
    language_model: Annotated[str | None, typer.Option("--lm", help="domain (default) or generic.")] = None,
) -> None:
    """The voice loop: wake on "Doctor"/"Hey Doctor", transcribe offline, plan or answer, speak back.

    Prints one JSON object per utterance: transcript, wake, intent, the plan's APIs or the answer, timings.
    """
    from server.settings import get_settings
    from server.voice.audio import AudioInputError, read_wav

    settings = get_settings()
    if bool(wav) == mic:
        _fail("give --wav FILE (one or more) or --mic")
    if language_model not in (None, "domain", "generic"):
        _fail("--lm must be domain or generic")
    recordings = []
    for path in wav or []:
        try:
            recordings.append((str(path), read_wav(path)))
        except AudioInputError as exc:
            _fail(str(exc))
    loop = _build_loop(settings, server, token, reply_dir, mic if speak is None else speak, language_model, mic)
    if mic:
        from server.voice.mic import MicrophoneError, utterances

        try:
            for n, samples in enumerate(utterances(settings.voice.vad_window_s, settings.voice.vad_mode,
                                                   settings.voice.max_utterance_s), 1):
                _turn(loop, samples, f"mic:{n}")
        except MicrophoneError as exc:
            _fail(str(exc), EXIT_UNAVAILABLE)
        except KeyboardInterrupt:
            return
    for source, samples in recordings:
        _turn(loop, samples, source)


def _turn(loop, samples, source: str) -> None:  # type: ignore[no-untyped-def]
    from server.voice.loop import ServiceError
    from server.voice.tts import SpeechError

    try:
        _emit(loop.hear(samples, source).to_json())
    except (ServiceError, SpeechError) as exc:
        _fail(str(exc), EXIT_UNAVAILABLE)


def _build_loop(settings, server, token, reply_dir, play, language_model, mic):  # type: ignore[no-untyped-def]
    from server.llm.base import ModelNotAvailableError
    from server.voice.loop import InProcess, OverHttp, VoiceLoop
    from server.voice.stt import build_transcriber
    from server.voice.tts import Speaker, SpeechError
    from server.voice.wake import WakeWord

    cfg = settings.voice
    if mic:
        from server.voice.mic import MicrophoneError, check_microphone

        try:
            check_microphone()
        except MicrophoneError as exc:
            _fail(str(exc), EXIT_UNAVAILABLE)
    try:
        speaker = Speaker(cfg.tts_voice, cfg.tts_speed, play=play, out_dir=reply_dir, espeak=cfg.espeak)
    except SpeechError as exc:
        _fail(str(exc), EXIT_UNAVAILABLE)
    try:
        transcriber = build_transcriber(settings, language_model)
    except (FileNotFoundError, RuntimeError) as exc:
        _fail(f"speech recogniser: {exc}", EXIT_UNAVAILABLE)
    url = server or cfg.server_url
    if url:
        understanding = OverHttp(url, token or os.environ.get("USPILOT_TOKEN"), cfg.request_timeout_s)
    else:
        from server.services import build_services

        try:
            understanding = InProcess(build_services(settings))
        except ModelNotAvailableError as exc:
            _fail(str(exc), EXIT_UNAVAILABLE)
    wake = WakeWord(cfg.wake_phrases, cfg.wake_window_words, cfg.wake_min_relative, cfg.wake_min_alone)
    return VoiceLoop(transcriber, understanding, wake, speaker, cfg.followup_s)


def bench_voice(
    items: Annotated[int, typer.Option(min=1, help="Instruction Set test requests spoken per voice and speed.")
                     ] = 16,
    voices: Annotated[str, typer.Option(help="Comma-separated espeak-ng voices.")] = "en-us,en-gb,en+f3",
    speeds: Annotated[str, typer.Option(help="Comma-separated speeds, words per minute.")] = "140,175,210",
    generic_items: Annotated[int, typer.Option(min=0, help="Requests per voice (at the middle speed) for the "
                                               "generic-model baseline (slow: ~1x real time).")] = 8,
    understand: Annotated[int, typer.Option(min=0, help="Transcripts also routed and planned by the real "
                                            "pipeline (intent and organ against the dataset's).")] = 0,
    as_json: Annotated[bool, typer.Option("--json", help="Print only the JSON object.")] = False,
    out: Annotated[Path | None, typer.Option(help="Also write the JSON here.")] = None,
) -> None:
    """Word error rate, wake-word hit and false-alarm rates and transcription latency on espeak-ng speech."""
    from server.settings import get_settings
    from server.voice.bench import run_voice_bench
    from server.voice.tts import SpeechError

    try:
        speed_list = [int(s) for s in speeds.split(",") if s.strip()]
    except ValueError:
        _fail("--speeds must be comma-separated integers")
    voice_list = [v.strip() for v in voices.split(",") if v.strip()]
    if not voice_list or not speed_list:
        _fail("give at least one voice and one speed")
    try:
        report = run_voice_bench(get_settings(), items=items, voices=voice_list, speeds=speed_list,
                                 generic_items=generic_items, understand=understand, progress=not as_json)
    except (SpeechError, FileNotFoundError) as exc:
        _fail(str(exc), EXIT_UNAVAILABLE)
    if out:
        out.write_text(json.dumps(report, indent=2) + "\n")
    _emit(report)
