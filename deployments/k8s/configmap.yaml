# Server settings that are not secret: environment variables with prefix USPILOT_ and nested
# delimiter __ (server/settings.py). Secrets (bearer-token hashes, Redis credentials) come from
# secret.yaml instead. To send generation to vLLM (vllm.yaml) use the overlay
# deployments/k8s-overlays/gpu/, which changes these keys:
#   USPILOT_LLM__BACKEND: openai
#   USPILOT_LLM__OPENAI_BASE_URL: http://vllm:8000/v1
#   USPILOT_LLM__OPENAI_MODEL: meta-llama/Meta-Llama-3-8B-Instruct
#   USPILOT_ROUTER__METHOD: zero-shot     (an OpenAI-compatible server exposes no hidden states)
apiVersion: v1
kind: ConfigMap
metadata:
  name: uspilot-server-config
  labels:
    app.kubernetes.io/name: uspilot-server
    app.kubernetes.io/part-of: uspilot
data:
  # The ACL user and password come from the uspilot-redis Secret (USPILOT_REDIS_USERNAME/PASSWORD)
  # and override any user:password here. A managed Redis: rediss://HOST:6380/0 (see redis.yaml).
  USPILOT_REDIS_URL: redis://redis:6379/0
  USPILOT_HOST: 0.0.0.0
  USPILOT_PORT: "8000"
  USPILOT_LLM__BACKEND: embedded
  USPILOT_LLM__DTYPE: auto  # bf16 where the CPU runs it natively (AMX, AVX512-BF16), else float32
  USPILOT_LLM__TORCH_THREADS: "1"
  # Browser front-ends allowed to call the API (JSON list). Replace with your console's origin.
  USPILOT_CORS_ORIGINS: '["https://console.uspilot.example"]'
  # One JSON object a line, for the cluster's log collector.
  USPILOT_LOG_FORMAT: json
