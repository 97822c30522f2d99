# Scale on CPU: the engine is CPU-bound, so CPU tracks load. For the queue-depth variant see
# hpa-queue-depth.example.yaml.
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: rlattack
spec:
  scaleTargetRef:
    apiVersion: apps/v1
    kind: Deployment
    name: rlattack
  minReplicas: 2
  maxReplicas: 10
  metrics:
    - type: Resource
      resource:
        name: cpu
        target:
          type: Utilization
          averageUtilization: 70
  behavior:
    scaleDown:
      stabilizationWindowSeconds: 300
