# Job uploads and results (BREATHVL_DATA_DIR=/data), written by the gateway and read
# and written by the worker: the compose volume `jobs-data`. Gateways and workers run
# on several nodes, so the claim must be ReadWriteMany (NFS, CephFS, Azure Files, EFS,
# Filestore): set the site's RWX storageClassName in the site overlay. Without RWX
# storage see docs/kubernetes.md ("Storage").
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: jobs-data
  labels:
    app.kubernetes.io/name: jobs-data
spec:
  accessModes: ["ReadWriteMany"]
  resources:
    requests:
      storage: 50Gi
