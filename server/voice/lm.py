"""The domain language model: a trigram model of how people ask USPilot for things, built from the
project's own texts, so the recogniser expects "scan the gallbladder and report to gastroenterology"
rather than any of the 130,000 words of general English.

Sources (surface text, normalised by :func:`server.voice.text.normalize`):
- the Instruction Set's train and val requests (``data/instructions/instruction_set.jsonl``; the test
  split is left out so the voice bench speaks requests the model never saw);
- each of those that names an organ again with every other organ of the API graph (the held-out organs
  included), so a request about the pancreas is as expected as one about the liver;
- the API graph's argument values (organs, departments, probes) in short command phrasings;
- the Question Set's seed questions (``data/questions``) and the live-command probes ("stop", "that hurts");
- every sentence once bare and once after each wake phrase ("doctor", "hey doctor"), and the wake
  phrases alone, since people also say "Hey Doctor" and wait.

The model is written as ARPA text with absolute discounting and Katz back-off weights (normalised per
history), and a pronunciation dictionary beside it (:mod:`server.voice.lexicon`); both are cached under
the cache folder by a digest of their inputs.
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import os
import re
from collections import Counter, defaultdict
from dataclasses import dataclass
from pathlib import Path

from server.datasets.organs import ORGANS
from server.project_paths import resolve_project_path
from server.voice.lexicon import build_lexicon
from server.voice.text import normalize
from shared.api_graph import ApiGraph

log = logging.getLogger(__name__)

#: Bumped when the corpus recipe or the estimator changes, so cached models are rebuilt.
RECIPE_VERSION = 1
#: Instruction Set splits the model is built from; ``test`` is what the voice bench speaks.
LM_SPLITS = ("train", "val")
ORDER = 3
#: Short phrasings the graph's argument values are put in (``{}`` is the value, e.g. "pancreas").
VALUE_TEMPLATES = ("scan the {}", "examine the {}", "please scan my {}", "{} ultrasound", "report to {}",
                   "send the report to {}", "use the {} probe", "check the {}")
#: How often each wake phrase stands alone, relative to one request.
WAKE_ALONE_WEIGHT = 50


@dataclass(frozen=True)
class DomainModel:
    """The files pocketsphinx loads, and what went into them."""

    lm_path: Path
    dict_path: Path
    vocabulary: int
    sentences: int
    missing_words: tuple[str, ...] = ()


def _write_atomic(path: Path, text: str) -> None:
    """Write beside, then rename: two processes building the same model never read half a file."""
    tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp")
    tmp.write_text(text, encoding="utf-8")
    os.replace(tmp, path)


def _read_jsonl(path: Path) -> list[dict]:
    if not path.is_file():
        return []
    return [json.loads(line) for line in path.read_text(encoding="utf-8").splitlines() if line.strip()]


def instruction_rows(data_dir: Path, splits: tuple[str, ...]) -> list[dict]:
    return [r for r in _read_jsonl(data_dir / "instructions" / "instruction_set.jsonl") if r.get("split") in splits]


def _graph_values(graph: ApiGraph) -> list[str]:
    values: set[str] = set()
    for api in graph.apis:
        for prop in (api.params or {}).get("properties", {}).values():
            values.update(v.replace("_", " ") for v in prop.get("enum", []) if isinstance(v, str))
    return sorted(values)


def domain_sentences(data_dir: Path, graph: ApiGraph) -> list[str]:
    """The corpus as surface text (before wake phrases), in a stable order."""
    requests = [r["instruction"] for r in instruction_rows(data_dir, LM_SPLITS)]
    organ_words = [p.words for p in ORGANS.values()]
    pattern = re.compile(r"\b(" + "|".join(sorted(map(re.escape, organ_words), key=len, reverse=True)) + r")\b",
                         re.IGNORECASE)
    swapped = []
    for text in requests:
        if pattern.search(text):
            swapped.extend(pattern.sub(other, text) for other in organ_words)
    values = [t.format(v) for v in _graph_values(graph) for t in VALUE_TEMPLATES]
    questions = [q["question"] for name in ("ultrasound_qa.jsonl", "hard_negatives.jsonl")
                 for q in _read_jsonl(data_dir / "questions" / name) if q.get("question")]
    live = [r["text"] for r in _read_jsonl(data_dir / "probes" / "live_commands.jsonl") if r.get("text")]
    return requests + swapped + values + questions + live


def arpa_text(sentences: list[list[str]], order: int = ORDER) -> str:
    """An ARPA back-off model of ``sentences`` (lists of words) with absolute discounting.

    The discount of each order is Ney's estimate n1 / (n1 + 2 n2); a history's back-off weight gives the
    mass it discounted to the lower order, renormalised over the words it never saw followed.
    """
    counts: list[Counter] = [Counter() for _ in range(order + 1)]
    for words in sentences:
        padded = ["<s>", *words, "</s>"]
        for n in range(1, order + 1):
            for i in range(len(padded) - n + 1):
                gram = tuple(padded[i:i + n])
                if n == 1 or gram[0] != "</s>":
                    counts[n][gram] += 1
    vocab = sorted(w for (w,) in counts[1])
    total = sum(c for (w,), c in counts[1].items() if w != "<s>")
    unigram = {w: (counts[1][(w,)] + 1) / (total + len(vocab)) for w in vocab if w != "<s>"}
    norm = sum(unigram.values())
    probs: list[dict[tuple, float]] = [{}, {(w,): p / norm for w, p in unigram.items()}]
    backoff: list[dict[tuple, float]] = [{} for _ in range(order + 1)]

    def lower_prob(gram: tuple) -> float:
        """P_backoff(w | shorter history) for the last word of ``gram``."""
        if len(gram) == 1:
            return probs[1].get(gram, 0.0)
        n = len(gram)
        if gram in probs[n]:
            return probs[n][gram]
        return backoff[n - 1].get(gram[:-1], 1.0) * lower_prob(gram[1:])

    for n in range(2, order + 1):
        n1 = sum(1 for c in counts[n].values() if c == 1)
        n2 = sum(1 for c in counts[n].values() if c == 2)
        discount = n1 / (n1 + 2 * n2) if n1 + 2 * n2 else 0.5
        by_history: dict[tuple, list[tuple[str, int]]] = defaultdict(list)
        for gram, c in counts[n].items():
            by_history[gram[:-1]].append((gram[-1], c))
        probs.append({})
        for history, followers in by_history.items():
            seen = sum(c for _, c in followers)
            kept = 0.0
            lower_seen = 0.0
            for word, c in followers:
                p = (c - discount) / seen
                probs[n][(*history, word)] = p
                kept += p
                lower_seen += lower_prob((*history[1:], word))
            left = max(1.0 - kept, 1e-12)
            backoff[n - 1][history] = left / max(1.0 - lower_seen, 1e-12)
    lines = ["\\data\\"] + [f"ngram {n}={len(counts[n]) if n == 1 else len(probs[n])}" for n in range(1, order + 1)]
    for n in range(1, order + 1):
        lines += ["", f"\\{n}-grams:"]
        grams = [(("<s>",), None)] + sorted(probs[n].items()) if n == 1 else sorted(probs[n].items())
        for gram, p in grams:
            logp = -99.0 if p is None else math.log10(p)
            bo = backoff[n].get(gram) if n < order else None
            lines.append(f"{logp:.4f}\t{' '.join(gram)}" + (f"\t{math.log10(bo):.4f}" if bo else ""))
    lines += ["", "\\end\\", ""]
    return "\n".join(lines)


def with_wake_phrases(sentences: list[str], wake_phrases: list[str]) -> list[list[str]]:
    """Each normalised sentence bare and after each wake phrase, plus the wake phrases alone."""
    out: list[list[str]] = []
    phrases = [normalize(p).split() for p in wake_phrases]
    for s in sentences:
        words = normalize(s).split()
        if not words:
            continue
        out.append(words)
        out.extend([*p, *words] for p in phrases)
    for p in phrases:
        out.extend([list(p)] * WAKE_ALONE_WEIGHT)
    return out


def spoken_forms(sentences: list[str]) -> dict[str, str]:
    """For each normalised word, the surface form espeak-ng should be asked to say: all-caps when the
    texts write it so (abbreviations are spelled out: "RUQ", "GP"), else lower case."""
    caps: Counter = Counter()
    lower: Counter = Counter()
    for s in sentences:
        for token in re.findall(r"[A-Za-z']+", s):
            key = token.lower().strip("'")
            (caps if token.isupper() and len(token) > 1 else lower)[key] += 1
    return {w: w.upper() for w, c in caps.items() if c > lower.get(w, 0)}


def build_domain_model(data_dir: Path, graph: ApiGraph, wake_phrases: list[str], cache_dir: Path,
                       espeak: str = "espeak-ng") -> DomainModel:
    """The cached domain model for these inputs, built (a few seconds) the first time."""
    data_dir = resolve_project_path(data_dir)
    surface = domain_sentences(data_dir, graph)
    if not surface:
        raise FileNotFoundError(f"no request texts under {data_dir} (data/instructions/instruction_set.jsonl)")
    sentences = with_wake_phrases(surface, wake_phrases)
    digest = hashlib.sha256(json.dumps([RECIPE_VERSION, ORDER, sentences]).encode()).hexdigest()[:16]
    folder = cache_dir / "voice" / digest
    lm_path, dict_path, meta_path = folder / "domain.arpa", folder / "domain.dict", folder / "meta.json"
    if meta_path.is_file():
        meta = json.loads(meta_path.read_text())
        return DomainModel(lm_path, dict_path, meta["vocabulary"], meta["sentences"], tuple(meta["missing"]))
    words = sorted({w for s in sentences for w in s})
    lines, missing = build_lexicon(words, spoken_forms(surface), espeak)
    if missing:
        log.warning("no pronunciation for %d words, left out of the model: %s", len(missing), missing[:20])
        dropped = set(missing)
        sentences = [s for s in sentences if not dropped.intersection(s)]
    folder.mkdir(parents=True, exist_ok=True)
    _write_atomic(dict_path, "\n".join(lines) + "\n")
    _write_atomic(lm_path, arpa_text(sentences))
    meta = {"vocabulary": len(words) - len(missing), "sentences": len(sentences), "missing": missing}
    _write_atomic(meta_path, json.dumps(meta))  # written last: its presence means the folder is complete
    return DomainModel(lm_path, dict_path, meta["vocabulary"], meta["sentences"], tuple(missing))
