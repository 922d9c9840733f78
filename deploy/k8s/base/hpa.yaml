# Scale on the queue: trajgen_queue_rows (a gauge on /metrics: goal rows waiting for the device)
# averaged over the pods. A Pods metric comes from the custom metrics API, which needs
# prometheus-adapter (deploy/k8s/monitoring/prometheus-adapter-values.yaml) or an equivalent.
# Target: about one full batch (max_batch_rows = 4096) waiting per pod.
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: trajgen
  labels:
    app.kubernetes.io/name: trajgen
    app.kubernetes.io/part-of: trajgen
spec:
  scaleTargetRef:
    apiVersion: apps/v1
    kind: Deployment
    name: trajgen
  minReplicas: 2
  maxReplicas: 8
  metrics:
    - type: Pods
      pods:
        metric:
          name: trajgen_queue_rows
        target:
          type: AverageValue
          averageValue: "4096"
  behavior:
    scaleUp:
      stabilizationWindowSeconds: 0
      policies:
        - type: Pods
          value: 2
          periodSeconds: 60
    scaleDown:
      # A new pod costs a warm-up (compile): scale down slowly.
      stabilizationWindowSeconds: 300
      policies:
        - type: Pods
          value: 1
          periodSeconds: 120
