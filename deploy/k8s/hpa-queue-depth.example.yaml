# Example, not in the kustomization: scale on the service's own queue instead of CPU. Needs a
# Prometheus adapter (e.g. prometheus-adapter) exposing the pods' `rlattack_queue_depth` gauge
# (engine requests admitted and waiting for a worker) as a custom metric, with a rule like:
#   - seriesQuery: 'rlattack_queue_depth{namespace!="",pod!=""}'
#     resources: {overrides: {namespace: {resource: namespace}, pod: {resource: pod}}}
#     metricsQuery: 'avg_over_time(<<.Series>>{<<.LabelMatchers>>}[1m])'
# A queue of more than one request per pod on average means requests wait for a worker.
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: rlattack-queue
spec:
  scaleTargetRef:
    apiVersion: apps/v1
    kind: Deployment
    name: rlattack
  minReplicas: 2
  maxReplicas: 10
  metrics:
    - type: Pods
      pods:
        metric:
          name: rlattack_queue_depth
        target:
          type: AverageValue
          averageValue: "1"
