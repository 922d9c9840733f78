apiVersion: v1
kind: Namespace
metadata:
  name: trajgen
  labels:
    app.kubernetes.io/part-of: trajgen
