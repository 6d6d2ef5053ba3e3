# vLLM serving the production 8B model through its OpenAI-compatible API (http://vllm:8000/v1),
# the same pinned release as docker-compose.yml's `vllm` service.
#
# OFF in the base (replicas: 0): the CPU stack needs no GPU, and a pod asking for nvidia.com/gpu on a
# cluster without one would sit Pending. The overlay deployments/k8s-overlays/gpu/ turns it on
# (replicas 1) and points the server at it (USPILOT_LLM__BACKEND=openai,
# USPILOT_LLM__OPENAI_BASE_URL=http://vllm:8000/v1):
#
#   kubectl apply -k deployments/k8s-overlays/gpu
#
# Needs a node with an NVIDIA GPU (>= 24 GB for 8B in bf16) and the NVIDIA device plugin, which
# advertises nvidia.com/gpu.
#
# Weights: downloaded on first start into the vllm-models PersistentVolumeClaim (HF_HOME), with the
# gated-model token from the uspilot-hf Secret (secret.yaml). Later starts read them from the volume.
# To serve a checkpoint that is already on the volume instead (no token, no download), copy it to
# /models/Meta-Llama-3-8B-Instruct and change args to
#   --model /models/Meta-Llama-3-8B-Instruct --served-model-name meta-llama/Meta-Llama-3-8B-Instruct
# and set HF_HUB_OFFLINE=1.
#
# Not run anywhere yet: the non-root user and read-only root filesystem below assume vLLM writes only
# under HOME, /tmp, /dev/shm and HF_HOME (all volumes here).
apiVersion: apps/v1
kind: Deployment
metadata:
  name: vllm
  labels:
    app.kubernetes.io/name: vllm
    app.kubernetes.io/part-of: uspilot
spec:
  replicas: 0
  # One GPU and a ReadWriteOnce volume: the old pod must go before the new one can start.
  strategy:
    type: Recreate
  selector:
    matchLabels:
      app.kubernetes.io/name: vllm
  template:
    metadata:
      labels:
        app.kubernetes.io/name: vllm
        app.kubernetes.io/part-of: uspilot
    spec:
      # Essential here, not only tidy: a Service named "vllm" would inject VLLM_PORT=tcp://..., which
      # vLLM reads as its own setting and refuses.
      enableServiceLinks: false
      automountServiceAccountToken: false
      securityContext:
        runAsNonRoot: true
        runAsUser: 1000
        runAsGroup: 1000
        fsGroup: 1000
        seccompProfile:
          type: RuntimeDefault
      tolerations:
        - key: nvidia.com/gpu
          operator: Exists
          effect: NoSchedule
      containers:
        - name: vllm
          # Pinned: OpenAICompatibleLLM.score relies on echo + logprobs with max_tokens=0; re-test on upgrade.
          image: vllm/vllm-openai:v0.11.0
          args: ["--model", "meta-llama/Meta-Llama-3-8B-Instruct", "--dtype", "bfloat16",
                 "--max-model-len", "8192", "--port", "8000"]
          env:
            - name: HF_TOKEN
              valueFrom:
                secretKeyRef: {name: uspilot-hf, key: token, optional: true}
            - name: HF_HOME
              value: /models/huggingface
            - name: HOME
              value: /home/vllm
            - name: VLLM_NO_USAGE_STATS
              value: "1"
            - name: DO_NOT_TRACK
              value: "1"
          ports:
            - name: http
              containerPort: 8000
          # The first start downloads ~16 GB and loads them onto the GPU: up to 30 minutes.
          startupProbe:
            httpGet:
              path: /health
              port: http
            periodSeconds: 10
            timeoutSeconds: 5
            failureThreshold: 180
          readinessProbe:
            httpGet:
              path: /health
              port: http
            periodSeconds: 10
            timeoutSeconds: 5
            failureThreshold: 3
          livenessProbe:
            httpGet:
              path: /health
              port: http
            periodSeconds: 30
            timeoutSeconds: 10
            failureThreshold: 3
          resources:
            requests:
              cpu: "4"
              memory: 24Gi
              nvidia.com/gpu: 1
            limits:
              cpu: "8"
              memory: 32Gi
              nvidia.com/gpu: 1
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: models
              mountPath: /models
            - name: home
              mountPath: /home/vllm
            - name: tmp
              mountPath: /tmp
            # PyTorch's shared memory between worker processes (compose uses ipc: host).
            - name: shm
              mountPath: /dev/shm
      volumes:
        - name: models
          persistentVolumeClaim:
            claimName: vllm-models
        - name: home
          emptyDir:
            sizeLimit: 8Gi
        - name: tmp
          emptyDir:
            sizeLimit: 2Gi
        - name: shm
          emptyDir:
            medium: Memory
            sizeLimit: 8Gi
---
apiVersion: v1
kind: Service
metadata:
  name: vllm
  labels:
    app.kubernetes.io/name: vllm
    app.kubernetes.io/part-of: uspilot
spec:
  type: ClusterIP
  selector:
    app.kubernetes.io/name: vllm
  ports:
    - name: http
      port: 8000
      targetPort: http
---
# The Hugging Face cache (weights) for vLLM. Binds on the cluster's default StorageClass; with
# WaitForFirstConsumer it stays Pending, harmlessly, until the GPU overlay starts the pod.
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: vllm-models
  labels:
    app.kubernetes.io/name: vllm
    app.kubernetes.io/part-of: uspilot
spec:
  accessModes: ["ReadWriteOnce"]
  resources:
    requests:
      storage: 60Gi
