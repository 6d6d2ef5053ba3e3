"""``uspilot bench voice``: the recogniser on the Instruction Set's test requests, spoken by espeak-ng.

Each request is synthesised twice per voice and speed, after "Hey Doctor," and bare: the first kind
scores word error rate and the wake hit rate, the second the false-alarm rate (a request without the
wake phrase that wakes the loop anyway) and WER too. Transcription latency is the decoder's wall time per
utterance, also as a ratio to the audio's length. The generic pocketsphinx model is the baseline, on
fewer utterances (it decodes at about real time here). ``understand`` sends transcripts through the real
router and planner and compares intent and organ with the dataset's.
"""

from __future__ import annotations

import json
import random
import sys
import tempfile
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np

from server.project_paths import resolve_project_path
from server.settings import Settings
from server.voice.audio import read_wav
from server.voice.lm import instruction_rows
from server.voice.stt import Transcriber, build_transcriber
from server.voice.text import normalize, word_error_rate, written_form
from server.voice.tts import synthesize
from server.voice.wake import WakeWord

WAKE_PREFIX = "Hey Doctor, "
SEED = 7


def pick_requests(data_dir: Path, n: int, wake: WakeWord) -> list[dict]:
    """``n`` test-split requests, taking the kinds (direct, symptom, single) in turn, reproducibly.

    Requests that already open with the wake word ("Doctor, that's hurting") are left out: spoken bare
    they would count as false alarms."""
    by_kind: dict[str, list[dict]] = defaultdict(list)
    for row in sorted(instruction_rows(data_dir, ("test",)), key=lambda r: r["id"]):
        if not wake.match(row["instruction"]).woke:
            by_kind[row["kind"]].append(row)
    if not by_kind:
        raise FileNotFoundError(f"no test-split requests in {data_dir}/instructions/instruction_set.jsonl")
    rng = random.Random(SEED)
    for rows in by_kind.values():
        rng.shuffle(rows)
    picked: list[dict] = []
    kinds = sorted(by_kind)
    while len(picked) < n and any(by_kind.values()):
        for kind in kinds:
            if by_kind[kind] and len(picked) < n:
                picked.append(by_kind[kind].pop())
    return picked


def _pct(values: list[float], q: float) -> float:
    return round(float(np.percentile(values, q)), 3) if values else 0.0


def _summary(records: list[dict]) -> dict[str, Any]:
    wake = [r for r in records if r["wake"]]
    bare = [r for r in records if not r["wake"]]
    out: dict[str, Any] = {
        "utterances": len(records),
        "wer": round(word_error_rate([r["ref"] for r in records], [r["hyp"] for r in records]), 4),
        "wer_wake_utterances": round(word_error_rate([r["ref"] for r in wake], [r["hyp"] for r in wake]), 4),
        "wake_hit_rate": round(sum(r["woke"] for r in wake) / len(wake), 4) if wake else None,
        "false_alarm_rate": round(sum(r["woke"] for r in bare) / len(bare), 4) if bare else None,
        # The same two rates from the transcript alone, without the wake word's acoustic check.
        "wake_hit_rate_text_only": round(sum(r["woke_text_only"] for r in wake) / len(wake), 4) if wake else None,
        "false_alarm_rate_text_only": round(sum(r["woke_text_only"] for r in bare) / len(bare), 4) if bare else None,
        "stt_s_p50": _pct([r["decode_s"] for r in records], 50),
        "stt_s_p95": _pct([r["decode_s"] for r in records], 95),
        "rtf_p50": _pct([r["rtf"] for r in records], 50),
        "rtf_p95": _pct([r["rtf"] for r in records], 95),
        "audio_s_mean": round(float(np.mean([r["audio_s"] for r in records])), 3) if records else 0.0,
    }
    return out


def _by(records: list[dict], key: str) -> dict[str, Any]:
    groups: dict[str, list[dict]] = defaultdict(list)
    for r in records:
        groups[str(r[key])].append(r)
    return {k: {m: v for m, v in _summary(g).items() if m in ("wer", "wake_hit_rate", "false_alarm_rate", "rtf_p50")}
            for k, g in sorted(groups.items())}


def _decode(transcriber: Transcriber, matchers: tuple[WakeWord, WakeWord], wav: Path, ref: str, **meta: Any
            ) -> dict[str, Any]:
    heard = transcriber.transcribe(read_wav(wav))
    match = matchers[0].match(heard.text, heard.words)
    return {**meta, "ref": normalize(ref), "hyp": heard.text, "woke": match.woke, "command": match.command,
            "woke_text_only": matchers[1].match(heard.text).woke,
            "decode_s": heard.decode_s, "audio_s": heard.audio_s, "rtf": heard.real_time_factor}


def run_voice_bench(settings: Settings, *, items: int, voices: list[str], speeds: list[int], generic_items: int,
                    understand: int = 0, progress: bool = True) -> dict[str, Any]:
    cfg = settings.voice
    wake = WakeWord(cfg.wake_phrases, cfg.wake_window_words, cfg.wake_min_relative, cfg.wake_min_alone)
    text_only = WakeWord(cfg.wake_phrases, cfg.wake_window_words)
    requests = pick_requests(resolve_project_path(cfg.data_dir), items, text_only)
    domain = build_transcriber(settings, "domain")
    middle = sorted(speeds)[len(speeds) // 2]
    records: dict[str, list[dict]] = {"domain": [], "generic": []}
    generic = build_transcriber(settings, "generic") if generic_items else None
    with tempfile.TemporaryDirectory(prefix="uspilot-voice-") as tmp:
        for voice in voices:
            for speed in speeds:
                for i, row in enumerate(requests):
                    for with_wake in (True, False):
                        text = (WAKE_PREFIX if with_wake else "") + row["instruction"]
                        wav = synthesize(text, Path(tmp) / "u.wav", voice, speed, cfg.espeak)
                        meta = {"voice": voice, "speed": speed, "wake": with_wake, "id": row["id"],
                                "kind": row["kind"], "organ": row["organ"], "text": row["instruction"]}
                        records["domain"].append(_decode(domain, (wake, text_only), wav, text, **meta))
                        if generic is not None and with_wake and speed == middle and i < generic_items:
                            records["generic"].append(_decode(generic, (wake, text_only), wav, text, **meta))
                if progress:
                    print(f"bench voice: {voice} at {speed} wpm done", file=sys.stderr)
    report: dict[str, Any] = {
        "requests": len(requests), "voices": voices, "speeds_wpm": speeds,
        "source": "Instruction Set test split (not in the domain model's corpus), espeak-ng",
        "domain": {**_summary(records["domain"]), "by_voice": _by(records["domain"], "voice"),
                   "by_speed": _by(records["domain"], "speed"), "by_kind": _by(records["domain"], "kind")},
    }
    if records["generic"]:
        report["generic"] = {**_summary(records["generic"]), "by_voice": _by(records["generic"], "voice"),
                             "note": f"wake utterances only, {middle} wpm, first {generic_items} requests"}
        same = [r for r in records["domain"] if r["wake"] and r["speed"] == middle
                and any(g["id"] == r["id"] and g["voice"] == r["voice"] for g in records["generic"])]
        report["domain_on_generic_subset"] = {k: v for k, v in _summary(same).items()
                                              if k in ("wer", "wake_hit_rate", "rtf_p50", "stt_s_p50")}
    if understand:
        report["understanding"] = _understanding(settings, records["domain"], understand)
    worst = sorted((r for r in records["domain"] if r["wake"]),
                   key=lambda r: -word_error_rate([r["ref"]], [r["hyp"]]))[:3]
    report["examples"] = [{k: r[k] for k in ("voice", "speed", "ref", "hyp")} for r in records["domain"][:2] + worst]
    return report


def _understanding(settings: Settings, records: list[dict], n: int) -> dict[str, Any]:
    """Intent and organ of planned transcripts (en-us-first wake utterances) against the dataset's."""
    from server.services import build_services

    services = build_services(settings)
    try:
        picked = [r for r in records if r["wake"]][:n]
        scored = {"transcript": [0, 0, 0], "reference": [0, 0, 0]}  # intent right, organ right, organ asked
        for r in picked:
            for which, text in (("transcript", written_form(r["command"] or r["hyp"])), ("reference", r["text"])):
                out = services.plan(text or "?").to_json()
                organ = next((s["args"]["organ"] for s in out["steps"] if "organ" in s.get("args", {})), None)
                scored[which][0] += out["intent"] == "robot"
                if r["organ"]:
                    scored[which][2] += 1
                    scored[which][1] += organ == r["organ"]
        return {which: {"requests": len(picked), "intent_robot": round(v[0] / len(picked), 4) if picked else None,
                        "organ_accuracy": round(v[1] / v[2], 4) if v[2] else None}
                for which, v in scored.items()}
    finally:
        services.close()


if __name__ == "__main__":  # pragma: no cover - a quick look without the CLI
    from server.settings import get_settings

    print(json.dumps(run_voice_bench(get_settings(), items=4, voices=["en-us"], speeds=[175], generic_items=1)))
