# Triton scales on the rollouts in flight per pod (disk_active_rollouts, exported by disk_rollout),
# read through prometheus-adapter (prometheus-adapter/values.yaml holds its rule). A rollout holds
# its server for its whole stream, and the step latency of a server grows with the rollouts it runs
# at once, so rollouts per pod is the load that the autoscaler should keep in bounds.
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: disk-triton
spec:
  scaleTargetRef:
    apiVersion: apps/v1
    kind: Deployment
    name: disk-triton
  # two at least: the PodDisruptionBudget (triton.yaml) then lets a drain take one pod while the other
  # serves; with one, a drain evicts it and every stream in flight is cut
  minReplicas: 2
  maxReplicas: 4
  metrics:
    - type: Pods
      pods:
        metric:
          name: disk_active_rollouts
        target:
          type: AverageValue
          averageValue: "4"  # size it from `make bench` (docs/scaling.md)
  behavior:
    scaleUp:
      stabilizationWindowSeconds: 30
      policies:
        - {type: Pods, value: 2, periodSeconds: 60}
    # slow down: a pod that leaves lets its rollouts finish (up to --exit-timeout-secs), and a
    # new Triton pod takes minutes to load its models
    scaleDown:
      stabilizationWindowSeconds: 600
      policies:
        - {type: Pods, value: 1, periodSeconds: 300}
