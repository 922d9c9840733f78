# Build the paper's look-up table (3,996,993 goals) in shards: an Indexed Job whose pod i runs
# `trajgen lut --shard i/N` into one parts directory on a shared volume; then merge (merge/).
#   kubectl apply -k deploy/k8s/lut
#   kubectl -n trajgen wait --for=condition=complete --timeout=24h job/trajgen-lut-build
#   kubectl apply -k deploy/k8s/lut/merge
# Separate from the service overlays so that deploying the service never starts a LUT build.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
namespace: trajgen
resources:
  - pvc.yaml
  - job-build.yaml
images:
  - name: trajgen
    newTag: 0.1.0
