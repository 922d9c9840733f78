apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: trajgen
spec:
  minReplicas: 2
  maxReplicas: 16
