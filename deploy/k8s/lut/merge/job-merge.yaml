apiVersion: batch/v1
kind: Job
metadata:
  name: trajgen-lut-merge
  labels:
    app.kubernetes.io/name: trajgen
    app.kubernetes.io/component: lut
    app.kubernetes.io/part-of: trajgen
spec:
  backoffLimit: 2
  ttlSecondsAfterFinished: 604800
  template:
    metadata:
      labels:
        app.kubernetes.io/name: trajgen
        app.kubernetes.io/component: lut
        app.kubernetes.io/part-of: trajgen
    spec:
      restartPolicy: Never
      automountServiceAccountToken: false
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      containers:
        - name: merge
          image: trajgen
          imagePullPolicy: IfNotPresent
          # Fails, naming the missing chunks, if a shard has not finished.
          args: ["lut", "--merge", "--output=/data/lut-paper.npz"]
          resources:
            requests:
              cpu: "1"
              memory: 2Gi
            limits:
              memory: 4Gi
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: data
              mountPath: /data
            - name: tmp
              mountPath: /tmp
      volumes:
        - name: data
          persistentVolumeClaim:
            claimName: trajgen-lut
        - name: tmp
          emptyDir: {}
