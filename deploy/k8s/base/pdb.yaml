# Voluntary disruptions (node drains, cluster upgrades) take down one pod of each service at a
# time. No budget for the trainer: it has one replica on a ReadWriteOnce volume, and a budget
# of zero disruptions would block every drain.
#
# A fusion pod's sessions end with it (after CAPSULE_SHUTDOWN_GRACE_MS), and so do the sessions
# whose downstream stream ran on an evicted preprocess or magloc pod, until issue 20 items 3
# and 4 land: a budget limits how many go at once, it does not save them.
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: capsule-fusion
  labels: {app.kubernetes.io/name: capsule-fusion, app.kubernetes.io/part-of: capsule}
spec:
  maxUnavailable: 1
  selector:
    matchLabels: {app.kubernetes.io/name: capsule-fusion}
---
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: capsule-preprocess
  labels: {app.kubernetes.io/name: capsule-preprocess, app.kubernetes.io/part-of: capsule}
spec:
  maxUnavailable: 1
  selector:
    matchLabels: {app.kubernetes.io/name: capsule-preprocess}
---
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: capsule-magloc
  labels: {app.kubernetes.io/name: capsule-magloc, app.kubernetes.io/part-of: capsule}
spec:
  maxUnavailable: 1
  selector:
    matchLabels: {app.kubernetes.io/name: capsule-magloc}
