# The pods meet the "restricted" Pod Security Standard; the namespace enforces it.
apiVersion: v1
kind: Namespace
metadata:
  name: capsule-prod
  labels:
    pod-security.kubernetes.io/enforce: restricted
    pod-security.kubernetes.io/warn: restricted
