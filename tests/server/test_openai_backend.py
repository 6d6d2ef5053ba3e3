"""The OpenAI-compatible backend against a real HTTP peer on loopback.

vLLM cannot run here, so the peer is a minimal /v1/completions server that computes with the real
embedded model and answers in the OpenAI completions format (``echo`` + ``logprobs`` with
``text_offset``, ``token_logprobs`` starting with null). It checks the client's request shape and its
offset arithmetic; it does not replace testing against a pinned vLLM release on a GPU box.
"""

from __future__ import annotations

import socket
import threading
import time
from collections.abc import Iterator

import pytest
import torch
import uvicorn
from fastapi import FastAPI

from server.llm.base import BackendCapabilityError, LLMBackend
from server.llm.openai_http import OpenAICompatibleLLM

pytestmark = pytest.mark.model


def _peer(llm: LLMBackend) -> FastAPI:
    app = FastAPI()

    @app.post("/v1/completions")
    def completions(body: dict) -> dict:
        prompts = body["prompt"] if isinstance(body["prompt"], list) else [body["prompt"]]
        choices = []
        for index, prompt in enumerate(prompts):
            if body.get("echo") and body.get("max_tokens") == 0:
                enc = llm.tokenizer(prompt, add_special_tokens=False, return_offsets_mapping=True)
                ids = torch.tensor([enc.input_ids])
                with torch.inference_mode():
                    logp = torch.log_softmax(llm.model(input_ids=ids).logits[0].float(), dim=-1)
                token_lp = [None] + [float(logp[i - 1, t]) for i, t in enumerate(enc.input_ids) if i > 0]
                choices.append({"index": index, "text": prompt, "logprobs": {
                    "tokens": llm.tokenizer.convert_ids_to_tokens(enc.input_ids), "token_logprobs": token_lp,
                    "text_offset": [start for start, _ in enc.offset_mapping]}})
            else:
                text = llm.generate([prompt], max_new_tokens=body["max_tokens"], stop=body.get("stop", ()))[0]
                choices.append({"index": index, "text": text, "logprobs": None})
        return {"object": "text_completion", "model": body["model"], "choices": choices}

    return app


@pytest.fixture(scope="module")
def peer_url(llm: LLMBackend) -> Iterator[str]:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    server = uvicorn.Server(uvicorn.Config(_peer(llm), host="127.0.0.1", port=port, log_level="warning"))
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    deadline = time.monotonic() + 20
    while not server.started and time.monotonic() < deadline:
        time.sleep(0.05)
    assert server.started, "the loopback completions peer did not start"
    yield f"http://127.0.0.1:{port}/v1"
    server.should_exit = True
    thread.join(timeout=10)


def test_scores_match_the_local_model(peer_url: str, llm: LLMBackend) -> None:
    remote = OpenAICompatibleLLM(peer_url, model="smollm2", max_new_tokens=32)
    context, cands = "The capital of France is", [" Paris", " a banana", " purple"]
    got = remote.score(context, cands)
    assert got == pytest.approx(llm.score(context, cands), abs=0.3)
    assert max(range(3), key=got.__getitem__) == 0
    pairs = [("Robot action: Interrupt. Stops the motion.\nSaid:", " stop"),
             ("Robot action: ProbeChange. Changes the probe.\nSaid:", " stop")]
    assert remote.score_pairs(pairs) == pytest.approx(llm.score_pairs(pairs), abs=0.3)


def test_generation_and_capabilities(peer_url: str, llm: LLMBackend) -> None:
    remote = OpenAICompatibleLLM(peer_url, model="smollm2", max_new_tokens=16)
    prompt = llm.chat_prompt("Name one organ in the abdomen.")
    assert remote.generate([prompt], max_new_tokens=16) == llm.generate([prompt], max_new_tokens=16)
    with pytest.raises(BackendCapabilityError, match="hidden states"):
        remote.hidden_states(["x"], [-1])
