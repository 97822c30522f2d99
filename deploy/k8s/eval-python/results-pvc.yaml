# The shards' parts and the merged report.
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: rlattack-eval-python-results
spec:
  accessModes: ["ReadWriteMany"]
  resources:
    requests:
      storage: 1Gi
