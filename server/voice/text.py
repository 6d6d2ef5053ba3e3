"""One normal form for spoken text: what the language model is built from, what a transcript is scored
against, and what the wake-word matcher reads.

Lower case, words only, digits spelled out ("18 cm" → "eighteen cm", "2.5" → "two point five") the way
espeak-ng and people say them, hyphens and slashes as word breaks, apostrophes kept ("i've").
"""

from __future__ import annotations

import re

_ONES = ["zero", "one", "two", "three", "four", "five", "six", "seven", "eight", "nine", "ten", "eleven", "twelve",
         "thirteen", "fourteen", "fifteen", "sixteen", "seventeen", "eighteen", "nineteen"]
_TENS = ["", "", "twenty", "thirty", "forty", "fifty", "sixty", "seventy", "eighty", "ninety"]


def number_words(n: int) -> str:
    """English words for 0 ≤ n < 1,000,000 ("one hundred twenty three"); larger numbers digit by digit."""
    if n < 20:
        return _ONES[n]
    if n < 100:
        return _TENS[n // 10] + ("" if n % 10 == 0 else " " + _ONES[n % 10])
    if n < 1000:
        rest = n % 100
        return _ONES[n // 100] + " hundred" + ("" if rest == 0 else " " + number_words(rest))
    if n < 1_000_000:
        rest = n % 1000
        return number_words(n // 1000) + " thousand" + ("" if rest == 0 else " " + number_words(rest))
    return " ".join(_ONES[int(d)] for d in str(n))


def normalize(text: str) -> str:
    """The spoken-word form of ``text`` (see the module docstring)."""
    s = text.lower().replace("’", "'")
    s = re.sub(r"(\d)\.(\d)", r"\1 point \2", s)
    s = re.sub(r"[^a-z0-9']+", " ", s)
    s = re.sub(r"(?<=[a-z])(?=\d)|(?<=\d)(?=[a-z])", " ", s)  # "3x" → "3 x", "t2" → "t 2"
    words = []
    for token in s.split():
        token = token.strip("'")
        if not token:
            continue
        words.append(number_words(int(token)) if token.isdigit() else token)
    return " ".join(words)


def word_error_rate(references: list[str], hypotheses: list[str]) -> float:
    """Corpus WER (edits over reference words) of normalised texts, by jiwer."""
    import jiwer

    pairs = [(r, h) for r, h in zip(references, hypotheses, strict=True) if r]
    if not pairs:
        return 0.0
    # jiwer refuses an empty hypothesis string; a lone placeholder counts as the insertion it is not, so
    # empty hypotheses are scored as all-deletions by hand.
    words = sum(len(r.split()) for r, _ in pairs)
    errors = 0.0
    for r, h in pairs:
        errors += len(r.split()) if not h else jiwer.wer(r, h) * len(r.split())
    return errors / words


#: Words a spoken question starts with; the transcript gets its question mark back when it does.
QUESTION_STARTERS = frozenset(
    ["what", "why", "how", "when", "where", "which", "who", "whose", "whom", "is", "are", "was", "were", "do", "does", "did", "can", "could", "should", "would", "will", "shall", "may", "might", "must", "have", "has", "am", "isn't", "aren't", "don't", "doesn't", "can't"])


def written_form(spoken_text: str) -> str:
    """A transcript as the router's training texts are written: a capital, "I", and the end mark.

    The recogniser gives bare lower-case words; the router and planner learnt on written requests,
    and a question reads as one more surely with its question mark ("what is a thyroid nodule?").
    """
    words = spoken_text.split()
    if not words:
        return ""
    words = ["I" if w == "i" else "I" + w[1:] if w.startswith("i'") else w for w in words]
    text = " ".join(words)
    end = "?" if words[0] in QUESTION_STARTERS else "."
    return text[0].upper() + text[1:] + end
