# Voluntary disruptions (node drains, cluster upgrades) keep at least one server replica serving;
# with the HPA's minimum of 2 that still lets one pod move at a time.
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: uspilot-server
  labels:
    app.kubernetes.io/name: uspilot-server
    app.kubernetes.io/part-of: uspilot
spec:
  minAvailable: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: uspilot-server
