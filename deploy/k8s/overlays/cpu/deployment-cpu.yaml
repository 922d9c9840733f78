apiVersion: apps/v1
kind: Deployment
metadata:
  name: trajgen
spec:
  template:
    spec:
      containers:
        - name: trajgen
          resources:
            requests:
              cpu: "4"
              memory: 4Gi
            limits:
              cpu: "4"
              memory: 4Gi
