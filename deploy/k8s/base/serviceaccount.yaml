apiVersion: v1
kind: ServiceAccount
metadata:
  name: trajgen
  labels:
    app.kubernetes.io/name: trajgen
    app.kubernetes.io/part-of: trajgen
automountServiceAccountToken: false   # the service never talks to the API server
