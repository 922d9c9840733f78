# The planning service: one process per pod (REST 8000 + gRPC 50051 over one engine).
# No `replicas`: the HPA (hpa.yaml) owns the count, and `kubectl apply` must not reset it.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: trajgen
  labels:
    app.kubernetes.io/name: trajgen
    app.kubernetes.io/component: server
    app.kubernetes.io/part-of: trajgen
spec:
  revisionHistoryLimit: 5
  selector:
    matchLabels:
      app.kubernetes.io/name: trajgen
      app.kubernetes.io/component: server
  strategy:
    type: RollingUpdate
    rollingUpdate:
      maxSurge: 1
      maxUnavailable: 0
  template:
    metadata:
      labels:
        app.kubernetes.io/name: trajgen
        app.kubernetes.io/component: server
        app.kubernetes.io/part-of: trajgen
      annotations:
        # For annotation-based Prometheus scraping (the HPA's trajgen_queue_rows comes from here).
        prometheus.io/scrape: "true"
        prometheus.io/port: "8000"
        prometheus.io/path: /metrics
    spec:
      serviceAccountName: trajgen
      automountServiceAccountToken: false
      # Shutdown budget: preStop sleep (10 s) while endpoints drop the pod, then SIGTERM:
      # readiness 503, the queue drains for up to TRAJGEN_DRAIN_GRACE_S (20 s), then the gRPC
      # server gets the same grace for in-flight calls: 10 + 2 x 20 = 50 s < 60 s.
      terminationGracePeriodSeconds: 60
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      topologySpreadConstraints:
        - maxSkew: 1
          topologyKey: kubernetes.io/hostname
          whenUnsatisfiable: ScheduleAnyway
          labelSelector:
            matchLabels:
              app.kubernetes.io/name: trajgen
              app.kubernetes.io/component: server
      containers:
        - name: trajgen
          image: trajgen
          imagePullPolicy: IfNotPresent
          args: ["serve"]
          ports:
            - name: http
              containerPort: 8000
              protocol: TCP
            - name: grpc
              containerPort: 50051
              protocol: TCP
          env:
            - name: TRAJGEN_DRAIN_GRACE_S
              value: "20"
            - name: TRAJGEN_API_TOKEN      # bearer auth when the Secret exists, off otherwise
              valueFrom:
                secretKeyRef:
                  name: trajgen-api-token
                  key: token
                  optional: true
          # Warm-up (load the model, compile every bucket) happens before readiness; liveness
          # starts only after the first success here: up to 60 x 5 s = 300 s.
          startupProbe:
            httpGet:
              path: /readyz
              port: http
            periodSeconds: 5
            timeoutSeconds: 3
            failureThreshold: 60
          readinessProbe:
            httpGet:
              path: /readyz
              port: http
            periodSeconds: 5
            timeoutSeconds: 3
            failureThreshold: 2
          livenessProbe:
            httpGet:
              path: /healthz
              port: http
            periodSeconds: 10
            timeoutSeconds: 5
            failureThreshold: 3
          lifecycle:
            preStop:
              # Keep serving while kube-proxy, DNS and client-side balancers drop this pod;
              # SIGTERM (and the drain) follows.
              exec:
                command: ["sleep", "10"]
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
            - name: tmp
              mountPath: /tmp
      volumes:
        - name: tmp
          emptyDir:
            sizeLimit: 256Mi
