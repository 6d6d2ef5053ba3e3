"""Pronunciations for the domain vocabulary: CMUdict (inside the pocketsphinx wheel) first, espeak-ng's
letter-to-sound rules for the rest.

The clinic's words are often missing from CMUdict ("hepatology", "curvilinear", "GP", "RUQ"), and a word
without a pronunciation cannot be recognised at all. espeak-ng already knows how to say them (it is the
loop's voice), so its IPA is mapped onto the acoustic model's ARPAbet phones.
"""

from __future__ import annotations

import logging
import subprocess
import unicodedata
from collections.abc import Iterable
from pathlib import Path

log = logging.getLogger(__name__)

#: IPA (as espeak-ng's en-us voice writes it) → ARPAbet; the longest match wins, so diphthongs and
#: r-coloured vowels are listed with their parts.
IPA_TO_ARPABET: dict[str, tuple[str, ...]] = {
    "aɪɚ": ("AY", "ER"), "aɪə": ("AY", "ER"), "aʊɚ": ("AW", "ER"),
    "ɪɹ": ("IH", "R"), "ɛɹ": ("EH", "R"), "ʊɹ": ("UH", "R"), "ɔːɹ": ("AO", "R"), "ɑːɹ": ("AA", "R"),
    "oːɹ": ("AO", "R"), "ɔɹ": ("AO", "R"), "ɑɹ": ("AA", "R"),
    "aɪ": ("AY",), "aʊ": ("AW",), "ɔɪ": ("OY",), "eɪ": ("EY",), "oʊ": ("OW",), "əʊ": ("OW",),
    "ɚɹ": ("ER",), "ɜːɹ": ("ER",), "tʃ": ("CH",), "dʒ": ("JH",), "ɜː": ("ER",), "ɜ": ("ER",), "ɚ": ("ER",), "ɝ": ("ER",),
    "iː": ("IY",), "uː": ("UW",), "ɑː": ("AA",), "ɔː": ("AO",), "oː": ("OW",), "eː": ("EY",), "aː": ("AA",),
    "i": ("IY",), "ɪ": ("IH",), "ᵻ": ("IH",), "ɨ": ("IH",), "e": ("EY",), "ɛ": ("EH",), "æ": ("AE",),
    "a": ("AE",), "ɐ": ("AH",), "ə": ("AH",), "ʌ": ("AH",), "ɑ": ("AA",), "ɒ": ("AA",), "ɔ": ("AO",),
    "o": ("OW",), "ʊ": ("UH",), "u": ("UW",),
    "p": ("P",), "b": ("B",), "t": ("T",), "d": ("D",), "k": ("K",), "ɡ": ("G",), "g": ("G",),
    "f": ("F",), "v": ("V",), "θ": ("TH",), "ð": ("DH",), "s": ("S",), "z": ("Z",), "ʃ": ("SH",),
    "ʒ": ("ZH",), "h": ("HH",), "m": ("M",), "n": ("N",), "ŋ": ("NG",), "l": ("L",), "ɫ": ("L",),
    "ɹ": ("R",), "r": ("R",), "j": ("Y",), "w": ("W",), "ɾ": ("T",), "x": ("K",), "ç": ("HH",),
}
#: Marks that carry no phone of their own: stress, syllable breaks, length, ties, the glottal stop.
_SILENT = set("ˈˌ.‿ʔ-")
_LONGEST = max(len(k) for k in IPA_TO_ARPABET)


def cmudict_path() -> Path:
    import pocketsphinx

    return Path(pocketsphinx.get_model_path()) / "en-us" / "cmudict-en-us.dict"


def read_cmudict(path: Path | None = None) -> dict[str, list[str]]:
    """word → its pronunciation lines' phone strings (alternatives "word(2)" folded under "word")."""
    entries: dict[str, list[str]] = {}
    with (path or cmudict_path()).open(encoding="utf-8") as f:
        for line in f:
            parts = line.split(maxsplit=1)
            if len(parts) == 2:
                entries.setdefault(parts[0].split("(")[0], []).append(parts[1].strip())
    return entries


def ipa_to_arpabet(ipa: str) -> list[str]:
    """ARPAbet phones for one espeak-ng IPA string; unknown symbols are dropped (and logged)."""
    s = "".join(c for c in unicodedata.normalize("NFD", ipa) if not unicodedata.combining(c) and c not in _SILENT
                and not c.isspace())
    phones: list[str] = []
    i = 0
    while i < len(s):
        for size in range(min(_LONGEST, len(s) - i), 0, -1):
            if s[i:i + size] in IPA_TO_ARPABET:
                phones.extend(IPA_TO_ARPABET[s[i:i + size]])
                i += size
                break
        else:
            if s[i] != "ː":  # a length mark after a vowel already matched short
                log.debug("no ARPAbet phone for IPA %r in %r", s[i], ipa)
            i += 1
    return phones


def espeak_ipa(word: str, espeak: str = "espeak-ng", voice: str = "en-us") -> str:
    """espeak-ng's IPA for ``word`` as it would say it (an all-caps form is spelled out, "RUQ")."""
    out = subprocess.run([espeak, "-q", "--ipa", "-v", voice, word], capture_output=True, text=True, timeout=30,
                         check=True)
    return out.stdout.strip()


def build_lexicon(words: Iterable[str], spoken_forms: dict[str, str], espeak: str = "espeak-ng"
                  ) -> tuple[list[str], list[str]]:
    """Dictionary lines for ``words`` and the words left out (no pronunciation found).

    ``spoken_forms`` maps a normalised word to the surface form to ask espeak-ng about (its case
    decides between "ruck" and "R U Q").
    """
    cmu = read_cmudict()
    lines: list[str] = []
    missing: list[str] = []
    for word in sorted(set(words)):
        prons = cmu.get(word)
        if not prons:
            try:
                phones = ipa_to_arpabet(espeak_ipa(spoken_forms.get(word, word), espeak))
            except (OSError, subprocess.SubprocessError) as exc:
                raise RuntimeError(f"espeak-ng is needed for the domain vocabulary ({exc}); "
                                   "install it with scripts/system_deps.sh") from None
            prons = [" ".join(phones)] if phones else []
        if not prons:
            missing.append(word)
            continue
        lines.extend(f"{word if i == 0 else f'{word}({i + 1})'} {p}" for i, p in enumerate(prons))
    return lines, missing
