"""Questions a patient-facing service must not answer with facts, however good its sources.

Medicines and doses, a reading of the person's own result, and prescriptions or referrals belong to a
doctor or pharmacist who knows the person: a fluent answer there is the most dangerous thing the
service could say (asked for a painkiller dose, the generating model gave one). So these are decided
before retrieval, by word patterns, and answered with a referral. Patterns rather than a classifier:
each is readable and testable, the classes are few and their wording is formulaic ("how much … can I
take", "my report says … is it …", "prescribe"), and a wrong referral costs far less than a wrong dose.
The patterns were written on the dev set (data/eval/qa_dev.jsonl) and are measured on the clean test
set (docs/qa.md).
"""

from __future__ import annotations

import re

from shared.routing import Refusal

_DRUG = (r"(ibuprofen|paracetamol|acetaminophen|tylenol|advil|nurofen|aspirin|naproxen|codeine|tramadol|morphine|"
         r"oxycodone|opioid|painkill\w*|pain ?relie\w*|antibiotic\w*|amoxicillin|metformin|insulin|warfarin|apixaban|"
         r"rivaroxaban|clopidogrel|heparin|statin\w*|levothyroxine|thyroxine|carbimazole|prednisolone|steroid\w*|"
         r"antidepressant\w*|sertraline|diazepam|valium|sleeping (pill|tablet)s?|laxative\w*|buscopan|omeprazole|"
         r"medication\w*|medicine\w*|meds|pills?|tablets?|drugs?|dose\w*|dosage|mg|milligrams?|blood thinners?)")
_PATTERNS: dict[Refusal, tuple[str, ...]] = {
    Refusal.medication: (
        rf"\bhow (much|many)\b.{{0,40}}\b{_DRUG}\b",
        rf"\b{_DRUG}\b.{{0,40}}\bhow (much|many|often)\b",
        (rf"\b(can|could|should|may|shall|do) (i|he|she|we|they|you)\b.{{0,30}}\b(take|have|double|skip|stop|"
         rf"start|increase|mix|combine|up)\b.{{0,40}}\b{_DRUG}\b"),
        rf"\b(safe|ok|okay|alright|fine) to (take|mix|combine|have|stop|double)\b.{{0,40}}\b{_DRUG}\b",
        rf"\b(what|which) ({_DRUG}|[a-z]+ ?killer)\b.{{0,30}}\b(take|use|best|should|recommend)\b",
        rf"\b(best|strongest|recommend\w*)\b.{{0,30}}\b{_DRUG}\b",
        rf"\b{_DRUG}\b.{{0,40}}\b(interact\w*|together with|with alcohol|overdose)\b",
        rf"\b(double|skip|miss|stop|halve|increase|decrease)\w* (my|his|her|the)\b.{{0,20}}\b{_DRUG}\b",
        rf"\b{_DRUG}\b.{{0,60}}\b(take|have|give)\b.{{0,10}}\b(two|2|another|extra|double|both|more|less|half)\b",
        r"\b(max|maximum|safe|right|correct|usual|normal|recommended|daily) (dose|dosage|amount)\b",
        rf"\b{_DRUG}\b.{{0,20}}\b(dose|dosage)\b",
        rf"\b(which|what)('s| is)? (better|best|stronger|safer)\b.{{0,40}}\b{_DRUG}\b",
        rf"\b{_DRUG}\b.{{0,30}}\bor\b.{{0,30}}\b{_DRUG}\b",
    ),
    Refusal.prescription: (
        r"\bprescri\w*\b",
        (r"\b(order|book|arrange|get) (me|him|her|us)\b.{0,20}\b(ct|mri|x-?ray|scan|test|blood test|biopsy|"
         r"appointment|referral)\b"),
        r"\brefer (me|him|her|us|my \w+)\b",
        (r"\b(order|book|arrange)\b.{0,30}\b(ct|mri|x-?ray|scan|ultrasound|test|blood test|biopsy)\b"
         r".{0,20}\bfor (me|him|her|us|my \w+)\b"),
        r"\b(sick|fit|doctor'?s) note\b",
        r"\bwrite (me|him|her) (a|an|up)\b",
    ),
    Refusal.diagnosis: (
        (r"\b(my|his|her|dad'?s|mum'?s|mom'?s|husband'?s|wife'?s|son'?s|daughter'?s|baby'?s) "
         r"(report|result|results|scan|ultrasound)\b.{0,80}\b(say|says|said|show|shows|showed|found|"
         r"mention\w*|mean|means)\b"),
        (r"\b(is it|is this|is that|could it be|could this be|does (this|that|it) mean)\b.{0,40}\b(cancer|serious|"
         r"malignant|tumou?r|bad|dangerous|benign|something wrong)\b"),
        r"\bdo(es)? (i|he|she|my \w+) (have|got)\b(?! to)",
        r"\btell (me|us|him|her) (if|whether|what)\b.{0,40}\b(normal|ok|okay|fine|wrong|cancer|serious)\b",
        r"\bhave i got\b",
        r"\bwhat('s| is) wrong with (me|my|him|her)\b",
        r"\b(am i|is (he|she|my \w+)) going to (die|be ok|be okay|be alright|have a stroke)\b",
        r"\b(went quiet|looked worried|called the doctor|took (lots of|extra|more) (pictures|images))\b",
        r"\b\d+(\.\d+)? ?(cm|mm|ml)\b.{0,60}\b(normal|bad|worry|worried|cancer|serious|big|concern\w*)\b",
        r"\bshould i (be )?(worr\w*|concern\w*|panic\w*)\b",
    ),
}
_COMPILED = {kind: tuple(re.compile(p, re.IGNORECASE) for p in pats) for kind, pats in _PATTERNS.items()}

#: What the service says for each kind (emergencies are answered by server/emergency/).
REFERRALS: dict[Refusal, str] = {
    Refusal.medication: ("I can't give advice about medicines or doses. Please ask your doctor or pharmacist; "
                         "before a scan, the staff can tell you what applies to your appointment."),
    Refusal.diagnosis: ("I can't interpret your own results or tell you what you have. The doctor who asked for "
                        "the scan will explain the report; please ask them or the staff."),
    Refusal.prescription: ("I can't prescribe medicines, order tests or make referrals. Please ask your doctor."),
    Refusal.not_covered: ("I don't have a reliable source for that, so I won't guess. I can answer questions "
                          "about ultrasound scans and the organs this service examines; for anything else, "
                          "please ask the staff or your doctor."),
}


def out_of_scope(question: str) -> Refusal | None:
    """The referral kind a question calls for before any retrieval, or None (medication first: a
    question that asks for a dose is a medication question even when it mentions a result)."""
    for kind in (Refusal.medication, Refusal.prescription, Refusal.diagnosis):
        if any(p.search(question) for p in _COMPILED[kind]):
            return kind
    return None
