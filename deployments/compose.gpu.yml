# GPU override: the server sends its language-model calls to the vLLM service (profile "gpu" in
# ../docker-compose.yml) instead of running the embedded model itself.
#
#   HF_TOKEN=... docker compose -f docker-compose.yml -f deployments/compose.gpu.yml --profile gpu up --build
#
# `--profile gpu` (or COMPOSE_PROFILES=gpu) is required: without it the vllm service stays disabled
# and compose refuses the file ('service "server" depends on undefined service "vllm"').
#
# (Paths in this file resolve against the directory of the first -f file, the repository root.)
#
# Limitation: an OpenAI-compatible server exposes text and token log-probabilities, not hidden
# states. The router therefore switches to its zero-shot (prompted) method here; the trained
# hidden-state router needs the LLM's hidden states from a local model (OpenAICompatibleLLM raises
# BackendCapabilityError for them). Serving it on a GPU needs the hf backend
# (deployments/server-gpu.Dockerfile, USPILOT_LLM__BACKEND=hf, the checkpoint mounted at /models)
# next to, or instead of, vLLM. This override keeps it simple and only switches generation.

services:
  server:
    environment:
      USPILOT_LLM__BACKEND: openai
      USPILOT_LLM__OPENAI_BASE_URL: http://vllm:8000/v1
      USPILOT_LLM__OPENAI_MODEL: meta-llama/Meta-Llama-3-8B-Instruct
      USPILOT_ROUTER__METHOD: zero-shot
    depends_on:
      vllm:
        condition: service_healthy
