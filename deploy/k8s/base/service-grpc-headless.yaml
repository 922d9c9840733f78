# gRPC through a headless Service: DNS returns one A record per ready pod, so clients balance
# per call themselves. A ClusterIP Service would not: kube-proxy balances TCP connections, and
# gRPC multiplexes every call over one long-lived HTTP/2 connection, pinning a client to one pod.
# Clients: target "dns:///trajgen-grpc-headless.trajgen.svc.cluster.local:50051" with the
# service config {"loadBalancingConfig": [{"round_robin": {}}]} (docs/deploy.md).
apiVersion: v1
kind: Service
metadata:
  name: trajgen-grpc-headless
  labels:
    app.kubernetes.io/name: trajgen
    app.kubernetes.io/component: server
    app.kubernetes.io/part-of: trajgen
spec:
  clusterIP: None
  publishNotReadyAddresses: false   # warming and draining pods leave DNS
  selector:
    app.kubernetes.io/name: trajgen
    app.kubernetes.io/component: server
  ports:
    - name: grpc
      port: 50051
      targetPort: grpc
      protocol: TCP
      appProtocol: grpc
