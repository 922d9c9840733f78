# maxReplicas = the GPUs this service may take (one pod each).
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: trajgen
spec:
  minReplicas: 1
  maxReplicas: 4
