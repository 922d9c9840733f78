# trajgen service, accelerator-agnostic base (docs/deploy.md). Deploy an overlay, not this:
#   kubectl apply -k deploy/k8s/overlays/cpu     # or deploy/k8s/overlays/gpu
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
namespace: trajgen
resources:
  - namespace.yaml
  - serviceaccount.yaml
  - deployment.yaml
  - service.yaml
  - service-grpc-headless.yaml
  - hpa.yaml
  - pdb.yaml
images:
  - name: trajgen          # `kustomize edit set image trajgen=REGISTRY/trajgen:TAG` in an overlay
    newTag: 0.1.0
