# The base plus vLLM on a GPU, with the server's generation sent to it:
#
#   kubectl apply -k deployments/k8s-overlays/gpu
#
# An OpenAI-compatible server gives text and log-probabilities, not hidden states, so the router
# switches to its zero-shot (prompted) method; the trained hidden-state router needs a local model
# (deployments/server-gpu.Dockerfile with USPILOT_LLM__BACKEND=hf).
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - ../../k8s
patches:
  - target:
      kind: Deployment
      name: vllm
    patch: |-
      - op: replace
        path: /spec/replicas
        value: 1
  - target:
      kind: ConfigMap
      name: uspilot-server-config
    patch: |-
      - op: replace
        path: /data/USPILOT_LLM__BACKEND
        value: openai
      - op: add
        path: /data/USPILOT_LLM__OPENAI_BASE_URL
        value: http://vllm:8000/v1
      - op: add
        path: /data/USPILOT_LLM__OPENAI_MODEL
        value: meta-llama/Meta-Llama-3-8B-Instruct
      - op: add
        path: /data/USPILOT_ROUTER__METHOD
        value: zero-shot
