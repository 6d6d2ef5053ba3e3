# USPilot local stack: Redis + the inference server (embedded SmolLM2 on CPU) + the robot agent (MuJoCo sim).
#
#   docker compose up --build                  # redis + server on http://127.0.0.1:8000
#   curl -s http://127.0.0.1:8000/health
#
# GPU generation through vLLM (needs an NVIDIA GPU, the NVIDIA container toolkit and a Hugging Face
# token with access to the Llama 3 weights):
#
#   HF_TOKEN=... docker compose -f docker-compose.yml -f deployments/compose.gpu.yml --profile gpu up --build
#
# Settings are environment variables with prefix USPILOT_ and nested delimiter __ (server/settings.py).

name: uspilot

services:
  redis:
    image: redis:7-alpine
    # Streams between the server and the robot agent are live traffic, not records: keep nothing on disk.
    command: ["redis-server", "--save", "", "--appendonly", "no"]
    healthcheck:
      test: ["CMD", "redis-cli", "ping"]
      interval: 5s
      timeout: 3s
      retries: 10
    restart: unless-stopped

  server:
    build:
      context: .
      dockerfile: deployments/server.Dockerfile
      args:
        TORCH_INDEX: https://download.pytorch.org/whl/cpu
        PRECONVERT: "1"
    image: uspilot-server:local
    environment:
      USPILOT_REDIS_URL: redis://redis:6379/0
      USPILOT_LLM__BACKEND: embedded
      USPILOT_LLM__DTYPE: bfloat16
      USPILOT_LLM__TORCH_THREADS: "1"
    ports:
      - "127.0.0.1:8000:8000"
    volumes:
      # A fresh named volume is seeded with the model converted at build time; later starts reuse it.
      - model-cache:/cache
    depends_on:
      redis:
        condition: service_healthy
    healthcheck:
      test:
        - CMD
        - python
        - -c
        - >-
          import urllib.request, sys;
          sys.exit(0 if urllib.request.urlopen('http://127.0.0.1:8000/health', timeout=4).status == 200 else 1)
      interval: 15s
      timeout: 5s
      retries: 5
      start_period: 120s
    restart: unless-stopped

  # The robot PC's daemon on the simulated cell (robot_agent/). It reads plans from the robot's command
  # stream, re-validates them against the graph, runs them with force control and streams telemetry,
  # frames and reports back. No torch in this image.
  agent:
    build:
      context: .
      dockerfile: deployments/agent.Dockerfile
    image: uspilot-agent:local
    environment:
      USPILOT_AGENT_DAEMON__REDIS_URL: redis://redis:6379/0
      USPILOT_AGENT_DAEMON__ROBOT_ID: robot-1
    volumes:
      - exam-data:/data
    depends_on:
      redis:
        condition: service_healthy
    restart: unless-stopped

  # OpenAI-compatible generation server for the production 8B model; only with `--profile gpu`.
  # deployments/compose.gpu.yml points the server at it.
  vllm:
    profiles: ["gpu"]
    # Pinned: OpenAICompatibleLLM.score relies on echo + logprobs with max_tokens=0; re-test on upgrade.
    image: vllm/vllm-openai:v0.11.0
    command: ["--model", "meta-llama/Meta-Llama-3-8B-Instruct", "--dtype", "bfloat16", "--max-model-len", "8192"]
    environment:
      # The Llama 3 weights are gated: the token must have been granted access.
      HF_TOKEN: ${HF_TOKEN:-}
    volumes:
      - hf-cache:/root/.cache/huggingface
    ipc: host
    deploy:
      resources:
        reservations:
          devices:
            - driver: nvidia
              count: 1
              capabilities: [gpu]
    healthcheck:
      test: ["CMD", "python3", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/health', timeout=4)"]
      interval: 15s
      timeout: 5s
      retries: 5
      # First start downloads ~16 GB of weights.
      start_period: 900s
    restart: unless-stopped

volumes:
  model-cache:
  hf-cache:
  exam-data:
