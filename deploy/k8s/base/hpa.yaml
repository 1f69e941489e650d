# Autoscaling. Scaling down ends the sessions on the removed pod (issue 20 items 3 and 4 are
# not done), so both autoscalers scale up quickly and down slowly or not at all.
#
# Preprocess scales on CPU: its work is CPU-bound (one core per 30 fps stream at most, see
# preprocess.yaml), so utilization of the request tracks streams. Until fusion balances its
# streams over replicas (item 3), a new preprocess pod only gets the connections of fusion
# replicas started after it.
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
