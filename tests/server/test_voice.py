"""The voice loop on spoken commands that espeak-ng synthesises during the run: wake word, offline
transcription, the real router and planner behind it, the CLI, and bad audio input."""

from __future__ import annotations

import dataclasses
import json
import os
import re
import subprocess
import sys
import wave
from pathlib import Path

import numpy as np
import pytest
from fastapi.testclient import TestClient
from typer.testing import CliRunner

from server.cli import app as cli_app
from server.qa.base_answer import BaseModelQA
from server.services import Services
from server.settings import Settings
from server.voice.audio import SAMPLE_RATE, AudioInputError, read_wav, write_wav
from server.voice.lexicon import ipa_to_arpabet
from server.voice.lm import arpa_text
from server.voice.loop import PROMPT_AWAKE, InProcess, OverHttp, ServiceError, VoiceLoop
from server.voice.stt import Transcriber, build_transcriber
from server.voice.text import normalize, word_error_rate, written_form
from server.voice.tts import Speaker, synthesize
from server.voice.wake import WakeWord
from tests.server.conftest import OPERATOR_TOKEN

ENV = {**os.environ, "USPILOT_LLM__TORCH_THREADS": "1", "HF_HUB_OFFLINE": "1"}
SCAN = "Hey Doctor, please scan my thyroid and report to endocrinology."


@pytest.fixture(scope="module")
def transcriber(settings: Settings) -> Transcriber:
    return build_transcriber(settings)


@pytest.fixture(scope="module")
def wake(settings: Settings) -> WakeWord:
    return WakeWord(settings.voice.wake_phrases, settings.voice.wake_window_words,
                    settings.voice.wake_min_relative, settings.voice.wake_min_alone)


def spoken(tmp_path: Path, text: str, voice: str = "en-us", speed: int = 175) -> Path:
    return synthesize(text, tmp_path / f"{abs(hash((text, voice, speed)))}.wav", voice, speed)


def test_normal_form_spells_numbers_and_splits_words() -> None:
    assert normalize("Deepen to 18 cm, add 2.5 N; follow-up in 3x") == \
        "deepen to eighteen cm add two point five n follow up in three x"
    assert word_error_rate(["scan the liver"], ["scan a liver"]) == pytest.approx(1 / 3)
    assert word_error_rate(["scan the liver"], [""]) == 1.0
    assert written_form("what is a thyroid nodule") == "What is a thyroid nodule?"
    assert written_form("i've had pain scan my liver") == "I've had pain scan my liver."


def test_espeak_ipa_becomes_arpabet() -> None:
    """The clinic's words CMUdict lacks get their phones from espeak-ng's IPA (here as it writes them)."""
    assert ipa_to_arpabet("hˌɛpɐtˈɑːlədʒi") == ["HH", "EH", "P", "AH", "T", "AA", "L", "AH", "JH", "IY"]  # hepatology
    assert ipa_to_arpabet("kˈɜːvɪlˌɪnɪɹ") == ["K", "ER", "V", "IH", "L", "IH", "N", "IH", "R"]  # curvilinear
    assert ipa_to_arpabet("dʒˌiːpˈiː") == ["JH", "IY", "P", "IY"]  # GP


def test_language_model_is_normalised_per_history() -> None:
    """Every bigram history's seen mass plus its back-off mass sums to one (the ARPA file is a model)."""
    text = arpa_text([["scan", "the", "liver"], ["scan", "the", "kidney"], ["stop"]])
    uni, bi, bo = {}, {}, {}
    section = 0
    for line in text.splitlines():
        if line.startswith("\\") and "-grams" in line:
            section = int(line[1])
            continue
        parts = line.split("\t")
        if section == 1 and len(parts) >= 2:
            uni[parts[1]] = 10 ** float(parts[0])
            if len(parts) == 3:
                bo[parts[1]] = 10 ** float(parts[2])
        elif section == 2 and len(parts) >= 2:
            bi[tuple(parts[1].split())] = 10 ** float(parts[0])
    for history in ("scan", "the", "<s>"):
        seen = {w for (h, w) in bi if h == history}
        total = sum(bi[(history, w)] for w in seen) + bo[history] * sum(
            p for w, p in uni.items() if w not in seen and w != "<s>")
        assert total == pytest.approx(1.0, abs=1e-3), history


def test_wake_word_detected_and_command_transcribed(tmp_path: Path, transcriber: Transcriber,
                                                    wake: WakeWord) -> None:
    heard = transcriber.transcribe(read_wav(spoken(tmp_path, SCAN)))
    match = wake.match(heard.text, heard.words)
    assert match.woke, heard.text
    assert "thyroid" in match.command.split() and "endocrinology" in match.command.split(), heard.text
    assert heard.decode_s < heard.audio_s  # faster than real time, even on a shared 2-core machine


@pytest.mark.parametrize("voice", ["en-gb", "en+f3"])
def test_no_wake_word_no_wake(tmp_path: Path, transcriber: Transcriber, wake: WakeWord, voice: str) -> None:
    heard = transcriber.transcribe(read_wav(spoken(tmp_path, "Please scan my thyroid and report to endocrinology.",
                                                   voice)))
    assert not wake.match(heard.text, heard.words).woke, heard.text
    assert "thyroid" in heard.text.split()


def test_mid_sentence_doctor_is_not_a_wake_word(wake: WakeWord) -> None:
    assert not wake.match("please scan the liver and send it to the doctor").woke
    assert wake.match("hey doctor").woke and wake.match("hey doctor").command == ""


def test_loop_plans_a_spoken_scan_and_speaks_the_confirmation(tmp_path: Path, transcriber: Transcriber,
                                                              wake: WakeWord, services: Services) -> None:
    speaker = Speaker(out_dir=tmp_path / "replies")
    loop = VoiceLoop(transcriber, InProcess(services), wake, speaker)
    ignored = loop.hear(read_wav(spoken(tmp_path, "Scan the liver please.")), "no-wake")
    assert not ignored.woke and ignored.intent is None and ignored.reply is None
    turn = loop.hear(read_wav(spoken(tmp_path, SCAN, "en-gb", 140)), "scan")
    assert turn.woke and turn.intent == "robot" and turn.valid, turn
    assert turn.organ == "thyroid"
    assert {"detect_organ", "publish_report"} <= set(turn.apis)
    assert turn.reply.startswith("Plan ready") and "thyroid" in turn.reply
    with wave.open(turn.reply_wav) as reply:  # the confirmation was spoken to a real WAV
        assert reply.getnframes() / reply.getframerate() > 2.0


def test_bare_wake_phrase_then_the_request(tmp_path: Path, transcriber: Transcriber, wake: WakeWord,
                                           services: Services) -> None:
    now = [100.0]
    loop = VoiceLoop(transcriber, InProcess(services), wake, followup_s=8.0, clock=lambda: now[0])
    first = loop.hear(read_wav(spoken(tmp_path, "Hey Doctor.")))
    assert first.woke and first.reply == PROMPT_AWAKE and first.intent is None
    now[0] += 3.0
    second = loop.hear(read_wav(spoken(tmp_path, "Examine the kidney and report to nephrology.", "en+f3")))
    assert not second.woke and second.intent == "robot" and second.organ == "kidney", second
    now[0] += 30.0  # the follow-up window is over: a request without the wake word is ignored again
    third = loop.hear(read_wav(spoken(tmp_path, "Examine the kidney and report to nephrology.")))
    assert third.intent is None and third.reply is None


def test_spoken_command_planned_over_http(tmp_path: Path, transcriber: Transcriber, wake: WakeWord,
                                          client: TestClient) -> None:
    """The same loop against the HTTP app (bearer token, POST /plan): the server mode of `uspilot voice`."""
    loop = VoiceLoop(transcriber, OverHttp("http://testserver", OPERATOR_TOKEN, client=client), wake)
    turn = loop.hear(read_wav(spoken(tmp_path, "Doctor, examine the liver and report to hepatology.", "en-us", 210)))
    assert turn.woke and turn.intent == "robot" and turn.valid and turn.organ == "liver", turn
    assert re.fullmatch(r"[0-9a-f]{32}", turn.plan_id) and "publish_report" in turn.apis


def test_http_refusal_is_a_clear_error(tmp_path: Path, transcriber: Transcriber, wake: WakeWord,
                                       client: TestClient) -> None:
    loop = VoiceLoop(transcriber, OverHttp("http://testserver", "not-a-token", client=client), wake)
    with pytest.raises(ServiceError, match="refused the token"):
        loop.hear(read_wav(spoken(tmp_path, SCAN)))


def test_spoken_question_is_answered(tmp_path: Path, transcriber: Transcriber, wake: WakeWord,
                                     services: Services) -> None:
    """A question goes to QA (the real model, held to a short answer so the test stays quick)."""
    short = dataclasses.replace(services, qa=BaseModelQA(services.llm, max_new_tokens=12))
    loop = VoiceLoop(transcriber, InProcess(short), wake, Speaker(out_dir=tmp_path / "replies"))
    turn = loop.hear(read_wav(spoken(tmp_path, "Hey Doctor, what is a thyroid nodule?")))
    assert turn.woke and turn.intent == "qa" and turn.command.endswith("?"), turn
    assert turn.reply and turn.reply != PROMPT_AWAKE and turn.plan_id is None and turn.reply_wav


def test_resampling_keeps_duration_and_stereo_44k_still_works(tmp_path: Path, transcriber: Transcriber,
                                                              wake: WakeWord) -> None:
    source = read_wav(spoken(tmp_path, SCAN), rate=44100)
    stereo = tmp_path / "stereo.wav"
    with wave.open(str(stereo), "wb") as w:
        w.setnchannels(2)
        w.setsampwidth(2)
        w.setframerate(44100)
        w.writeframes(np.repeat(source, 2).astype("<i2").tobytes())
    samples = read_wav(stereo)
    assert abs(len(samples) / SAMPLE_RATE - len(source) / 44100) < 0.01
    heard = transcriber.transcribe(samples)
    assert wake.match(heard.text, heard.words).woke and "thyroid" in heard.text.split(), heard.text


@pytest.mark.parametrize(("make", "message"), [
    (None, "no such file"),
    (lambda p: p.write_text("RIFF? no, plain text"), "not a PCM WAV"),
    (lambda p: _wav(p, width=1, rate=16000), "8-bit samples"),
    (lambda p: _wav(p, width=2, rate=4000), "outside 8000..192000"),
    (lambda p: _wav(p, width=2, rate=16000, frames=0), "holds no audio"),
])
def test_bad_audio_is_a_clear_cli_error(tmp_path: Path, make, message: str) -> None:  # type: ignore[no-untyped-def]
    path = tmp_path / "in.wav"
    if make is not None:
        make(path)
    with pytest.raises(AudioInputError, match=message):
        read_wav(path)
    result = CliRunner().invoke(cli_app, ["voice", "--wav", str(path)])
    assert result.exit_code == 2 and message in result.stderr and "Traceback" not in result.output


def test_voice_needs_an_input() -> None:
    result = CliRunner().invoke(cli_app, ["voice"])
    assert result.exit_code == 2 and "--wav FILE" in result.stderr


def _wav(path: Path, width: int, rate: int, frames: int = 1600) -> None:
    with wave.open(str(path), "wb") as w:
        w.setnchannels(1)
        w.setsampwidth(width)
        w.setframerate(rate)
        w.writeframes(b"\x00" * width * frames)


def test_uspilot_voice_wav_end_to_end(tmp_path: Path) -> None:
    """The real command in its own process: a bare wake phrase, then the request, then a stray remark."""
    wake_wav = spoken(tmp_path, "Hey Doctor.")
    request = spoken(tmp_path, "Scan the gallbladder and report to gastroenterology.", "en-gb", 175)
    remark = spoken(tmp_path, "The patient is comfortable now.", "en+f3", 210)
    write_wav(tmp_path / "quiet.wav", np.zeros(SAMPLE_RATE))  # silence: heard as nothing, ignored
    proc = subprocess.run([sys.executable, "-m", "server.cli", "voice", "--wav", str(wake_wav), "--wav", str(request),
                           "--wav", str(remark), "--wav", str(tmp_path / "quiet.wav"),
                           "--reply-dir", str(tmp_path / "out")],
                          capture_output=True, text=True, env=ENV, timeout=300, check=False)
    assert proc.returncode == 0, proc.stderr
    turns = [json.loads(line) for line in proc.stdout.strip().splitlines()]
    assert len(turns) == 4
    assert turns[0]["woke"] and turns[0]["reply"] == PROMPT_AWAKE
    assert turns[1]["intent"] == "robot" and turns[1]["valid"] and turns[1]["organ"] == "gallbladder", turns[1]
    assert turns[2]["intent"] is None and turns[3]["intent"] is None
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == ["reply-001.wav", "reply-002.wav"]


def test_the_consoles_microphone_endpoint_transcribes_a_recording(client: TestClient, tmp_path: Path) -> None:
    """POST /voice/transcribe: a browser-rate recording of "Hey Doctor, ..." comes back as the request
    text with the wake word taken off; nothing is planned or executed by it."""
    samples = read_wav(spoken(tmp_path, SCAN))
    wav_48k = tmp_path / "browser.wav"
    write_wav(wav_48k, np.repeat(samples, 3), rate=48000)  # what a browser's AudioContext records
    resp = client.post("/voice/transcribe", content=wav_48k.read_bytes(), headers={"Content-Type": "audio/wav"})
    assert resp.status_code == 200, resp.text
    body = resp.json()
    assert body["woke"] is True and body["recogniser"] == "domain"
    assert "thyroid" in body["text"].lower() and "doctor" not in body["text"].lower()
    assert body["audio_s"] == pytest.approx(len(samples) / SAMPLE_RATE, abs=0.01)


def test_the_microphone_endpoint_refuses_bad_recordings(client: TestClient, settings: Settings) -> None:
    not_wav = client.post("/voice/transcribe", content=b"RIFF-but-not-really", headers={"Content-Type": "audio/wav"})
    assert not_wav.status_code == 422 and "not a PCM WAV" in not_wav.json()["detail"]
    empty = client.post("/voice/transcribe", content=b"", headers={"Content-Type": "audio/wav"})
    assert empty.status_code == 422 and "WAV recording" in empty.json()["detail"]
    huge = client.post("/voice/transcribe", content=b"\0" * (settings.voice.max_upload_bytes + 1),
                       headers={"Content-Type": "audio/wav"})
    assert huge.status_code == 413 and str(settings.voice.max_upload_bytes) in huge.json()["detail"]
    anonymous = client.post("/voice/transcribe", content=b"x", headers={"Authorization": ""})
    assert anonymous.status_code == 401
