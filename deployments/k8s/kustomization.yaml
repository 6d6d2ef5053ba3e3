# kubectl apply -k deployments/k8s
# The image is built locally (deployments/server.Dockerfile) and must be loadable by the cluster
# (kind load docker-image / minikube image load) or pushed; point at a registry with:
#   cd deployments/k8s && kustomize edit set image uspilot-server:local=REGISTRY/uspilot-server:TAG
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
namespace: uspilot
resources:
  - namespace.yaml
  - configmap.yaml
  - redis.yaml
  - server.yaml
images:
  - name: uspilot-server
    newTag: local
