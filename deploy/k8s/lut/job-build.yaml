# Pod i (JOB_COMPLETION_INDEX, 0..N-1) builds every N-th chunk starting at i. Chunks are written
# atomically and a rerun resumes, so a retried pod only redoes its unfinished chunks. Keep
# LUT_SHARDS equal to `completions`, and LUT_WORKERS equal to the CPU request (the default, one
# process per core, would count the node's cores, not the pod's).
apiVersion: batch/v1
kind: Job
metadata:
  name: trajgen-lut-build
  labels:
    app.kubernetes.io/name: trajgen
    app.kubernetes.io/component: lut
    app.kubernetes.io/part-of: trajgen
spec:
  completionMode: Indexed
  completions: 8
  parallelism: 8
  backoffLimitPerIndex: 3
  maxFailedIndexes: 0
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
        fsGroup: 10001          # the volume is writable by the image's user
        seccompProfile:
          type: RuntimeDefault
      containers:
        - name: lut
          image: trajgen
          imagePullPolicy: IfNotPresent
          env:
            # Set by the Job controller too; declared here so $(...) below expands for certain.
            - name: JOB_COMPLETION_INDEX
              valueFrom:
                fieldRef:
                  fieldPath: metadata.annotations['batch.kubernetes.io/job-completion-index']
            - name: LUT_SHARDS
              value: "8"
            - name: LUT_WORKERS
              value: "4"
          # --keep-parts: whichever shard finishes last merges; keeping the parts makes two shards
          # that finish together harmless. The merge Job (merge/) then merges once more and
          # removes them.
          args:
            - lut
            - --output=/data/lut-paper.npz
            - --shard=$(JOB_COMPLETION_INDEX)/$(LUT_SHARDS)
            - --workers=$(LUT_WORKERS)
            - --keep-parts
            - --quiet
          resources:
            requests:
              cpu: "4"
              memory: 4Gi
            limits:
              cpu: "4"
              memory: 8Gi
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
