# GPU nodes (NVIDIA device plugin): one pod per accelerator, the CUDA build of the image
# (docker build --build-arg JAX_EXTRA=cuda12 -t trajgen:0.1.0-cuda12 .).
#   kubectl apply -k deploy/k8s/overlays/gpu
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - ../../base
images:
  - name: trajgen
    newTag: 0.1.0-cuda12
patches:
  - path: deployment-gpu.yaml
  - path: hpa-gpu.yaml
