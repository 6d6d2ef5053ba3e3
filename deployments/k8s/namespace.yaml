apiVersion: v1
kind: Namespace
metadata:
  name: uspilot
  labels:
    app.kubernetes.io/part-of: uspilot
