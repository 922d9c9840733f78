# Run after job/trajgen-lut-build has completed (every shard done): joins the parts into
# /data/lut-paper.npz (+ .json sidecar) on the trajgen-lut volume and removes the parts.
#   kubectl apply -k deploy/k8s/lut/merge
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
namespace: trajgen
resources:
  - job-merge.yaml
images:
  - name: trajgen
    newTag: 0.1.0
