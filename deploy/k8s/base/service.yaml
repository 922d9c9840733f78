# REST behind a normal ClusterIP Service: HTTP/1.1 requests are balanced per connection by
# kube-proxy, which spreads well because HTTP clients open many short or pooled connections.
apiVersion: v1
kind: Service
metadata:
  name: trajgen
  labels:
    app.kubernetes.io/name: trajgen
    app.kubernetes.io/component: server
    app.kubernetes.io/part-of: trajgen
spec:
  type: ClusterIP
  selector:
    app.kubernetes.io/name: trajgen
    app.kubernetes.io/component: server
  ports:
    - name: http
      port: 8000
      targetPort: http
      protocol: TCP
      appProtocol: http
