# TEMPLATE, NOT CREDENTIALS. Every value marked REPLACE_ME must be replaced before use, and the filled-in
# copy must never be committed. tests/deploy/ fails if a value here looks like a real token or hash.
#
# Safer than editing this file: create the Secrets from the command line (or with sealed-secrets /
# external-secrets) and drop secret.yaml from kustomization.yaml:
#
#   kubectl -n uspilot create secret generic uspilot-auth \
#       --from-literal=tokens='[{"name":"console","role":"operator","sha256":"<sha256 hex>"}]'
#   kubectl -n uspilot create secret generic uspilot-redis \
#       --from-literal=server-username=uspilot-server --from-literal=server-password="$(openssl rand -hex 32)" \
#       --from-literal=agent-username=uspilot-agent --from-literal=agent-password="$(openssl rand -hex 32)"
#   kubectl -n uspilot create secret generic uspilot-hf --from-literal=token=hf_...   # only for vLLM
#
# The server refuses to start while the token placeholder is in place (sha256 must be 64 hex digits):
# a forgotten template fails loudly instead of running with a known credential.
apiVersion: v1
kind: Secret
metadata:
  name: uspilot-auth
  labels:
    app.kubernetes.io/name: uspilot-server
    app.kubernetes.io/part-of: uspilot
type: Opaque
stringData:
  # USPILOT_AUTH__TOKENS: JSON list of {"name", "role": viewer|operator, "sha256"}. Only the SHA-256 of
  # each bearer token is stored; the token itself goes to its holder and nowhere else.
  tokens: '[{"name":"console","role":"operator","sha256":"REPLACE_ME_sha256_hex_of_the_operator_token"},{"name":"wallboard","role":"viewer","sha256":"REPLACE_ME_sha256_hex_of_the_viewer_token"}]'
---
# Redis ACL users (redis.yaml creates them from these values at start). Use URL-safe passwords
# (openssl rand -hex 32): the agent's password travels inside its redis:// URL.
apiVersion: v1
kind: Secret
metadata:
  name: uspilot-redis
  labels:
    app.kubernetes.io/name: redis
    app.kubernetes.io/part-of: uspilot
type: Opaque
stringData:
  server-username: uspilot-server
  server-password: REPLACE_ME_server_redis_password
  agent-username: uspilot-agent
  agent-password: REPLACE_ME_agent_redis_password
---
# Hugging Face token for vLLM to download gated weights (vllm.yaml). Not needed when the weights are
# already on the model volume (HF_HUB_OFFLINE=1) or for the CPU stack.
apiVersion: v1
kind: Secret
metadata:
  name: uspilot-hf
  labels:
    app.kubernetes.io/name: vllm
    app.kubernetes.io/part-of: uspilot
type: Opaque
stringData:
  token: REPLACE_ME_hugging_face_token
