# Shards run on several nodes at once and write one parts directory: ReadWriteMany storage
# (NFS, CephFS, EFS, Filestore, ...). The paper's LUT is about 360 MB merged, the parts as much again.
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: trajgen-lut
  labels:
    app.kubernetes.io/name: trajgen
    app.kubernetes.io/component: lut
    app.kubernetes.io/part-of: trajgen
spec:
  accessModes: ["ReadWriteMany"]
  resources:
    requests:
      storage: 5Gi
