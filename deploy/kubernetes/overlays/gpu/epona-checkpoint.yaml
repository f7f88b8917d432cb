# Epona's weights for the Triton pods (and the KServe predictor): a volume holding the folder that
# `disk convert-epona --out DIR` writes (DIR/model.safetensors; docs/epona.md: Running Epona). Nothing here
# downloads weights: bind this claim to a volume you filled, e.g. a PersistentVolume on NFS or a cloud
# file store, or edit it for your storage class. ReadOnlyMany: every Triton pod mounts it read-only,
# on whichever node it runs; the files must be readable by uid 10001 (the image's user) or its group.
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: disk-epona-checkpoint
  labels: {app.kubernetes.io/name: disk-epona-checkpoint, app.kubernetes.io/component: inference}
spec:
  accessModes: [ReadOnlyMany]
  resources:
    requests: {storage: 16Gi}  # Epona nuPlan converted: about 3.3 GB in bf16, 6.6 GB in fp32
