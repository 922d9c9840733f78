# CPU nodes: Guaranteed QoS (requests = limits) so XLA's thread pool is not throttled mid-batch.
#   kubectl apply -k deploy/k8s/overlays/cpu
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - ../../base
patches:
  - path: deployment-cpu.yaml
  - path: hpa-cpu.yaml
