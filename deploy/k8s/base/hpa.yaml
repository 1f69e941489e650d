# Autoscaling. Scaling down a fusion pod ends its sessions (issue 20 item 4 is not done), so
# fusion's autoscaler scales up quickly and not down. A removed preprocess or magloc pod ends
# no session: fusion moves each session's stream to another pod (item 3, services/fusion
# README "Downstream replicas").
#
# Preprocess scales on CPU: its work is CPU-bound (one core per 30 fps stream at most, see
# preprocess.yaml), so utilization of the request tracks streams. Fusion re-resolves the
# headless Service every 5 s, so a new preprocess pod gets the next new sessions (the fewest
# sessions first); running sessions stay where they are.
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: capsule-preprocess
  labels: {app.kubernetes.io/name: capsule-preprocess, app.kubernetes.io/part-of: capsule}
spec:
  scaleTargetRef: {apiVersion: apps/v1, kind: Deployment, name: capsule-preprocess}
  minReplicas: 2
  maxReplicas: 8
  metrics:
    - type: Resource
      resource:
        name: cpu
        target: {type: Utilization, averageUtilization: 70}
  behavior:
    scaleUp:
      stabilizationWindowSeconds: 30
      policies:
        - {type: Pods, value: 2, periodSeconds: 60}
    scaleDown:
      stabilizationWindowSeconds: 1800
      policies:
        - {type: Pods, value: 1, periodSeconds: 600}
---
# Fusion scales on its sessions in flight: the gauge `fusion_sessions_active` it exports on
# :9090/metrics (services/fusion/src/metrics.rs), served to the autoscaler as a per-pod custom
# metric of the same name (custom.metrics.k8s.io, e.g. by prometheus-adapter; see
# deploy/README.md). Target: 4 sessions a pod on average, half of FUSION_MAX_SESSIONS.
# Scale-down is disabled: it would end the sessions of the pod removed. Scale down by hand
# (kubectl scale) when the pods are idle, until sessions survive a replica (item 4).
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: capsule-fusion
  labels: {app.kubernetes.io/name: capsule-fusion, app.kubernetes.io/part-of: capsule}
spec:
  scaleTargetRef: {apiVersion: apps/v1, kind: Deployment, name: capsule-fusion}
  minReplicas: 2
  maxReplicas: 8
  metrics:
    - type: Pods
      pods:
        metric: {name: fusion_sessions_active}
        target: {type: AverageValue, averageValue: "4"}
  behavior:
    scaleUp:
      stabilizationWindowSeconds: 0
      policies:
        - {type: Pods, value: 2, periodSeconds: 60}
    scaleDown:
      selectPolicy: Disabled
