# kubectl apply -k deployments/k8s              # the CPU stack: redis, server (2-6 replicas), agent robot-1
# kubectl apply -k deployments/k8s-overlays/gpu # the same plus vLLM on a GPU, the server pointed at it
#
# Fill in secret.yaml first (or create the Secrets by hand and drop it from this list): it is a
# template with placeholders, and the server refuses to start with them.
#
# The images are built locally (deployments/server.Dockerfile, deployments/agent.Dockerfile) and must
# be loadable by the cluster (kind load docker-image / minikube image load) or pushed; point at a
# registry with:
#   cd deployments/k8s && kustomize edit set image uspilot-server=REGISTRY/uspilot-server:TAG
#   cd deployments/k8s && kustomize edit set image uspilot-agent=REGISTRY/uspilot-agent:TAG
#
# Every manifest file in this folder is listed here (tests/deploy/ checks it).
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
namespace: uspilot
resources:
  - namespace.yaml
  - configmap.yaml
  - secret.yaml
  - redis.yaml
  - server.yaml
  - hpa.yaml
  - pdb.yaml
  - agent-robot-1.yaml
  - vllm.yaml
images:
  - name: uspilot-server
    newTag: local
  - name: uspilot-agent
    newTag: local
