# Scales the server (server.yaml) on CPU: the embedded model's forward passes are CPU-bound, so CPU
# utilisation against the 2-CPU request tracks load. Needs the metrics API (metrics-server).
# Scale-down is slow on purpose: a new replica pays a model load before it is ready.
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: uspilot-server
  labels:
    app.kubernetes.io/name: uspilot-server
    app.kubernetes.io/part-of: uspilot
spec:
  scaleTargetRef:
    apiVersion: apps/v1
    kind: Deployment
    name: uspilot-server
  minReplicas: 2
  maxReplicas: 6
  metrics:
    - type: Resource
      resource:
        name: cpu
        target:
          type: Utilization
          averageUtilization: 70
  behavior:
    scaleUp:
      stabilizationWindowSeconds: 30
      policies:
        - type: Pods
          value: 2
          periodSeconds: 60
    scaleDown:
      stabilizationWindowSeconds: 300
      policies:
        - type: Pods
          value: 1
          periodSeconds: 120
