apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: rlattack
spec:
  minAvailable: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: rlattack
      app.kubernetes.io/component: server
