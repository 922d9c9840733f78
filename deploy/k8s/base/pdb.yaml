# Voluntary disruptions (node drains, cluster upgrades) take one pod at a time.
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: trajgen
  labels:
    app.kubernetes.io/name: trajgen
    app.kubernetes.io/part-of: trajgen
spec:
  maxUnavailable: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: trajgen
      app.kubernetes.io/component: server
