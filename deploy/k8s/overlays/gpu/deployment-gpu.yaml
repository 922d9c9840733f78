apiVersion: apps/v1
kind: Deployment
metadata:
  name: trajgen
spec:
  strategy:
    # A surge pod would wait for a free GPU; replace one pod at a time instead.
    rollingUpdate:
      maxSurge: 0
      maxUnavailable: 1
  template:
    spec:
      tolerations:
        - key: nvidia.com/gpu
          operator: Exists
          effect: NoSchedule
      containers:
        - name: trajgen
          env:
            # The pod owns its GPU: let jax preallocate (lower it if something else shares it).
            - name: XLA_PYTHON_CLIENT_MEM_FRACTION
              value: "0.75"
          # CUDA initialisation + compiling every bucket: allow up to 120 x 5 s = 600 s.
          startupProbe:
            failureThreshold: 120
          resources:
            requests:
              cpu: "2"
              memory: 8Gi
              nvidia.com/gpu: 1
            limits:
              cpu: "4"
              memory: 16Gi
              nvidia.com/gpu: 1   # one pod per accelerator
