# USPilot local stack: Redis + the inference server (embedded SmolLM2 on CPU) + the robot agent (MuJoCo sim).
#
#   export USPILOT_AUTH__TOKENS='[{"name":"demo","role":"operator","sha256":"<sha256 hex of your token>"}]'
#   docker compose up --build                  # redis + server on http://127.0.0.1:8000 + agent robot-1
#   curl -s http://127.0.0.1:8000/health       # liveness: the process answers
#   curl -s http://127.0.0.1:8000/ready        # readiness: 200 once the model is loaded and Redis answers
#
# USPILOT_AUTH__TOKENS is required (compose stops with a message when it is unset). It holds the
# SHA-256 of each bearer token, never the token itself; put it in the shell environment or in a
# `.env` file next to this one (git-ignored, kept out of images by .dockerignore). How to make a
# token and its hash: deployments/README.md ("Tokens").
#
# Redis is password-less here (a local demo, bound to the compose network only). To run it with ACL
# users, as the Kubernetes manifests do, add the override:
#
#   docker compose -f docker-compose.yml -f deployments/compose.redis-acl.yml up --build
#
# GPU generation through vLLM (needs an NVIDIA GPU, the NVIDIA container toolkit and a Hugging Face
# token with access to the Llama 3 weights):
#
#   HF_TOKEN=... docker compose -f docker-compose.yml -f deployments/compose.gpu.yml --profile gpu up --build
#
# Settings are environment variables with prefix USPILOT_ and nested delimiter __ (server/settings.py;
# the agent's: prefix USPILOT_AGENT_, robot_agent/settings.py). tests/deploy/ checks that every
# USPILOT_ name below is a real settings field.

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
      USPILOT_LLM__DTYPE: auto  # bf16 where the CPU runs it natively, else float32
      USPILOT_LLM__TORCH_THREADS: "1"
      # JSON list of {"name", "role": viewer|operator, "sha256"}; hashes only, never the tokens.
      USPILOT_AUTH__TOKENS: ${USPILOT_AUTH__TOKENS:?set USPILOT_AUTH__TOKENS in the shell or in .env to a JSON list of token hashes - see deployments/README.md section Tokens}
      # Browser front-ends allowed to call the API (JSON list); none by default.
      USPILOT_CORS_ORIGINS: ${USPILOT_CORS_ORIGINS:-[]}
      # Readable logs for a terminal; the cluster manifests use json.
      USPILOT_LOG_FORMAT: ${USPILOT_LOG_FORMAT:-text}
    ports:
      - "127.0.0.1:8000:8000"
    volumes:
      # A fresh named volume is seeded with the model converted at build time; later starts reuse it.
      - model-cache:/cache
    depends_on:
      redis:
        condition: service_healthy
    # Liveness on /health (the process answers). /ready (model loaded and Redis answering) is what
    # Kubernetes routes traffic on; here nothing depends on the server, so /health is enough.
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
  # frames and reports back. No torch in this image. One agent per robot id, never two.
  agent:
    build:
      context: .
      dockerfile: deployments/agent.Dockerfile
    image: uspilot-agent:local
    environment:
      # A redis URL may carry an ACL user: redis://user:password@redis:6379/0 (compose.redis-acl.yml).
      USPILOT_AGENT_DAEMON__REDIS_URL: redis://redis:6379/0
      USPILOT_AGENT_DAEMON__ROBOT_ID: robot-1
    volumes:
      - exam-data:/data
    depends_on:
      redis:
        condition: service_healthy
    # Healthy while the daemon's heartbeat thread beats: the newest entry of {prefix}:{robot}:heartbeat
    # is under 10 s old by Redis's own clock (no clock skew between containers).
    healthcheck:
      test:
        - CMD
        - python
        - -c
        - >-
          import os, sys, redis;
          e = os.environ.get;
          r = redis.Redis.from_url(e('USPILOT_AGENT_DAEMON__REDIS_URL', 'redis://127.0.0.1:6379/0'), socket_connect_timeout=3, socket_timeout=3);
          last = r.xrevrange(e('USPILOT_AGENT_DAEMON__STREAM_PREFIX', 'uspilot') + ':' + e('USPILOT_AGENT_DAEMON__ROBOT_ID', 'robot-1') + ':heartbeat', count=1);
          s, us = r.time();
          sys.exit(0 if last and s * 1000 + us // 1000 - int(last[0][0].split(b'-')[0]) < 10000 else 1)
      interval: 15s
      timeout: 5s
      retries: 4
      start_period: 60s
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
