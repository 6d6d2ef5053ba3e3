"""Turning API descriptions and subtasks into the vectors LLMEG reads, with a disk cache.

The paper takes F_v from the LLM's last hidden layer over "a prompt plus the API description", and the
subtask embeddings e_w from the LLM too, or from a small sentence encoder where the backend exposes no
hidden states. Features of a fixed model never change, so they are computed once per text and kept:
training on UltraTool embeds ~9K subtasks, which costs minutes with the LLM and nothing the second time.
"""

from __future__ import annotations

import hashlib
import os
import re
import threading
from collections.abc import Sequence
from pathlib import Path
from typing import Literal, Protocol

import torch

from server.llm.base import LLMBackend

FeatureSource = Literal["minilm", "llm", "llm+minilm"]

#: The prompt the paper prefixes to each API description before reading the LLM's last hidden layer.
VERTEX_PROMPT = "API tool: "
#: Texts embedded per forward pass; bounded so a long graph never builds one huge padded batch.
ENCODE_BATCH = 32


class TextEncoder(Protocol):
    """Anything that maps texts to fixed-size float32 rows."""

    name: str
    dim: int

    def encode(self, texts: Sequence[str]) -> torch.Tensor: ...


def name_as_words(name: str) -> str:
    """"flight_search" → "flight search", "GetPersonMovieCredit" → "Get Person Movie Credit"."""
    return re.sub(r"(?<=[a-z0-9])(?=[A-Z])", " ", name.replace("_", " "))


def vertex_text(name: str, description: str) -> str:
    """The text of one API as the encoders read it: the prompt, the name as words, the description.

    Words, not identifiers: a sentence encoder reads "Get Person Movie Credit" far better than the
    CamelCase token soup of "GetPersonMovieCredit".
    """
    return f"{VERTEX_PROMPT}{name_as_words(name)}: {description}"


class SentenceFeatures:
    """all-MiniLM-L6-v2 mean-pooled, normalised embeddings (384-d)."""

    name = "minilm"

    def __init__(self) -> None:
        from server.llm.sentence_encoder import get_sentence_encoder

        self._encoder = get_sentence_encoder()
        self.dim = self._encoder.dim

    def encode(self, texts: Sequence[str]) -> torch.Tensor:
        return self._encoder.encode(list(texts)).float()


class LLMFeatures:
    """The LLM's last hidden layer, mean-pooled over the text's tokens and L2-normalised."""

    def __init__(self, llm: LLMBackend) -> None:
        self._llm = llm
        self.name = f"llm:{llm.name}"
        self.dim = llm.hidden_size

    def encode(self, texts: Sequence[str]) -> torch.Tensor:
        rows = [self._llm.embed(list(texts[i:i + ENCODE_BATCH]), layer=-1)
                for i in range(0, len(texts), ENCODE_BATCH)]
        return torch.nn.functional.normalize(torch.cat(rows).float(), dim=-1)


class ConcatFeatures:
    """Several encoders side by side: the LLM's view of the text and a sentence encoder's."""

    def __init__(self, parts: Sequence[TextEncoder]) -> None:
        self._parts = list(parts)
        self.name = "+".join(p.name for p in self._parts)
        self.dim = sum(p.dim for p in self._parts)

    def encode(self, texts: Sequence[str]) -> torch.Tensor:
        return torch.cat([p.encode(texts) for p in self._parts], dim=-1)


class CachedFeatures:
    """An encoder whose results are remembered per text, in memory and in one file per encoder.

    The file is rewritten atomically (temp file + rename) so two processes never read half a cache.
    """

    def __init__(self, encoder: TextEncoder, cache_dir: Path | None) -> None:
        self.encoder = encoder
        self.name = encoder.name
        self.dim = encoder.dim
        self._lock = threading.Lock()
        self._path = None
        if cache_dir is not None:
            digest = hashlib.sha256(encoder.name.encode()).hexdigest()[:16]
            self._path = Path(cache_dir) / "planner_features" / f"{digest}.pt"
        self._memory: dict[str, torch.Tensor] = self._read()

    def _read(self) -> dict[str, torch.Tensor]:
        if self._path is None or not self._path.is_file():
            return {}
        try:
            stored = torch.load(self._path, weights_only=True)
        except Exception:  # noqa: BLE001 - a corrupt cache is rebuilt, never trusted
            return {}
        if stored.get("name") != self.name:
            return {}
        return dict(zip(stored["texts"], stored["vectors"], strict=True))

    def _write(self) -> None:
        if self._path is None:
            return
        self._path.parent.mkdir(parents=True, exist_ok=True)
        texts = list(self._memory)
        vectors = torch.stack([self._memory[t] for t in texts])
        tmp = self._path.with_suffix(f".{os.getpid()}.tmp")
        torch.save({"name": self.name, "texts": texts, "vectors": vectors}, tmp)
        tmp.replace(self._path)

    def encode(self, texts: Sequence[str], remember: bool = True) -> torch.Tensor:
        """(len(texts), dim) float32 rows; only texts never seen before reach the encoder.

        ``remember=False`` (live requests) uses what is cached but keeps new texts out of it: the cache
        holds datasets and API texts, and must neither grow nor be rewritten to disk per request.
        """
        with self._lock:
            missing = list(dict.fromkeys(t for t in texts if t not in self._memory))
            fresh: dict[str, torch.Tensor] = {}
            if missing:
                fresh = dict(zip(missing, self.encoder.encode(missing).unbind(0), strict=True))
                if remember:
                    self._memory.update(fresh)
                    self._write()
            if not texts:
                return torch.empty(0, self.dim)
            return torch.stack([self._memory[t] if t in self._memory else fresh[t] for t in texts])


def build_features(source: FeatureSource, llm: LLMBackend | None, cache_dir: Path | None) -> CachedFeatures:
    """The cached encoder for ``source``; the LLM-backed ones need a backend with hidden states."""
    parts: list[TextEncoder] = []
    if source in ("llm", "llm+minilm"):
        if llm is None:
            raise ValueError(f"feature source {source!r} needs an LLM backend")
        parts.append(LLMFeatures(llm))
    if source in ("minilm", "llm+minilm"):
        parts.append(SentenceFeatures())
    encoder = parts[0] if len(parts) == 1 else ConcatFeatures(parts)
    return CachedFeatures(encoder, cache_dir)
