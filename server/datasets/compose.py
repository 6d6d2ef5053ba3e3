"""Composing Instruction Set entries from the hand-written parts in ``data/instructions/parts.json``.

Every composed entry is (text, ChainSpec, register): the labels are chosen first and the text is
written to say exactly that, so a composed label is right by construction. A seeded ``random.Random``
makes the composition reproducible.
"""

from __future__ import annotations

import random
import re
from dataclasses import dataclass
from typing import Any

from server.datasets.chains import ChainSpec
from server.datasets.organs import ORGANS, VESSELS

REGISTERS = ("patient", "sonographer", "doctor")
SIDED = ("carotid_artery", "kidney", "femoral_artery")
#: Extras that make sense for every organ, and the ones reserved for vessels.
GENERAL_EXTRAS = ("measure", "save_images", "breath_hold", "return_home", "position_patient", "locate_patient",
                  "apply_gel", "freeze_image", "set_imaging")
VESSEL_EXTRAS = ("doppler", "track_vessel")
_QUESTION_OPENERS = ("could", "can", "would")


@dataclass(frozen=True)
class Draft:
    text: str
    spec: ChainSpec
    register: str
    source: str


def _lc(s: str) -> str:
    return s[:1].lower() + s[1:] if s and not s.isupper() else s


def _cap(s: str) -> str:
    return s[:1].upper() + s[1:]


def tidy(text: str, question: bool) -> str:
    """One clean sentence: collapsed spaces, no space before punctuation, capital first, an ending."""
    text = re.sub(r"\s+", " ", text).strip()
    text = re.sub(r"\s+([,.;:!?])", r"\1", text)
    text = re.sub(r"^[,;:]\s*", "", text)
    text = re.sub(r",\s*,", ",", text)
    text = re.sub(r"([!?.]),", r"\1", text)
    text = _cap(text)
    if text and text[-1] not in ".!?":
        text += "?" if question else "."
    return text


class Composer:
    def __init__(self, parts: dict[str, Any], rng: random.Random) -> None:
        self.p = parts
        self.rng = rng

    def _opener(self, register: str) -> str:
        return self.rng.choice(self.p["openers"][register])

    def _organ_phrase(self, organ: str, register: str, side: str | None) -> str:
        table = self.p["organ_phrases"][organ]
        if side and "sided" in table:
            return self.rng.choice(table["sided"][register]).format(side=side)
        return self.rng.choice(table[register])

    def _extras(self, organ: str) -> tuple[str, ...]:
        pool = list(GENERAL_EXTRAS) + (list(VESSEL_EXTRAS) * 2 if organ in VESSELS else ["doppler"])
        k = self.rng.choices((0, 1, 2, 3), weights=(40, 32, 18, 10))[0]
        return tuple(sorted(set(self.rng.sample(pool, k))))

    def _department(self, organ: str) -> str | None:
        if self.rng.random() < 0.65:
            return None
        if self.rng.random() < 0.6:
            return ORGANS[organ].department
        return self.rng.choice(("radiology", "general_practice", "emergency"))

    def _tail(self, extras: tuple[str, ...], department: str | None) -> str:
        bits = [self.rng.choice(self.p["extra_phrases"][e]) for e in extras]
        if department:
            dept = self.rng.choice(self.p["department_words"][department])
            bits.append(self.rng.choice(self.p["department_phrases"]).format(dept=dept))
        return (" " + ", ".join(bits)) if bits else ""

    def _finish(self, body: str, opener: str, tail: str) -> str:
        asks = any(word.strip(",") in _QUESTION_OPENERS for word in opener.lower().split())
        return tidy(body + tail, asks)

    def examination(self, organ: str, kind: str) -> Draft:
        register = self.rng.choice(REGISTERS)
        side = self.rng.choice(("left", "right")) if organ in SIDED and self.rng.random() < 0.3 else None
        extras = self._extras(organ)
        department = self._department(organ)
        opener = self._opener(register)
        fields = {"opener": opener, "opener_lc": _lc(opener)}
        if kind == "direct":
            phrase = self._organ_phrase(organ, register, side)
            template = self.rng.choice(self.p["direct_templates"][register])
            fields |= {"organ": phrase, "organ_cap": _cap(phrase), "organ_short": self.p["organ_phrases"][organ]["short"]}
        else:
            side = None  # symptoms do not carry laterality here
            lay, clinical = self.rng.choice(self.p["symptoms"][organ])
            template = self.rng.choice(self.p["symptom_templates"][register])
            fields |= {"symptom": lay, "symptom_cap": _cap(lay), "symptom_noun": clinical,
                       "symptom_noun_cap": _cap(clinical)}
        text = self._finish(template.format(**fields), opener, self._tail(extras, department))
        return Draft(text, ChainSpec(kind=kind, organ=organ, side=side, extras=extras, department=department),
                     register, "composed")

    def known_finding(self, organ: str) -> Draft | None:
        """A symptom-kind request naming a finding by its HPO layperson synonym ("blood in urine")."""
        findings = self.p["hpo_findings"].get(organ)
        if not findings:
            return None
        register = self.rng.choice(REGISTERS)
        opener = self._opener(register)
        template = self.rng.choice(self.p["hpo_templates"][register])
        extras, department = self._extras(organ), self._department(organ)
        body = template.format(finding=self.rng.choice(findings), opener=opener, opener_lc=_lc(opener))
        return Draft(self._finish(body, opener, self._tail(extras, department)),
                     ChainSpec(kind="symptom", organ=organ, extras=extras, department=department), register, "composed")

    def partial(self, organ: str) -> Draft:
        option = self.rng.choice(self.p["partial_templates"])
        phrase = self._organ_phrase(organ, "sonographer", None)
        text = tidy(self.rng.choice(option["texts"]).format(organ=phrase, probe=ORGANS[organ].probe), False)
        return Draft(text, ChainSpec(kind="direct", organ=organ, only=tuple(option["only"])), "sonographer",
                     "composed")

    def single(self, api: str) -> Draft:
        register = self.rng.choice(REGISTERS)
        delta = None
        if api in ("increase_force", "decrease_force") and self.rng.random() < 0.3:
            words, delta = self.rng.choice(self.p["force_amounts"])
            verb = "increase the force" if api == "increase_force" else "decrease the force"
            verb = self.rng.choice([verb, "press harder" if api == "increase_force" else "press more gently"])
            text = f"{verb} {words}"
        else:
            text = self.rng.choice(self.p["single_phrases"][api])
        if self.rng.random() < 0.15:
            text = f"{self.rng.choice(['Doctor,', 'Hey Doctor,', 'Robot,'])} {text}"
        text = tidy(text + self.rng.choice(self.p["single_suffixes"]), False)
        return Draft(text, ChainSpec(kind="single", api=api, delta_n=delta), register, "composed")
