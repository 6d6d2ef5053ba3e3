# Server settings: environment variables with prefix USPILOT_ and nested delimiter __
# (server/settings.py). Switch to the production model by changing the LLM__ keys, e.g.
#   USPILOT_LLM__BACKEND: openai
#   USPILOT_LLM__OPENAI_BASE_URL: http://vllm:8000/v1
#   USPILOT_LLM__OPENAI_MODEL: meta-llama/Meta-Llama-3-8B-Instruct
apiVersion: v1
kind: ConfigMap
metadata:
  name: uspilot-server-config
  labels:
    app.kubernetes.io/name: uspilot-server
    app.kubernetes.io/part-of: uspilot
data:
  USPILOT_REDIS_URL: redis://redis:6379/0
  USPILOT_HOST: 0.0.0.0
  USPILOT_PORT: "8000"
  USPILOT_LLM__BACKEND: embedded
  USPILOT_LLM__DTYPE: bfloat16
  USPILOT_LLM__TORCH_THREADS: "1"
